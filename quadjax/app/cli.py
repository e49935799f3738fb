"""Command line: ``quadjax simulate | sweep | tune | compare | worst-case | sensitivity |
failure-prob | battery``.

Bad input is reported as one line on stderr with exit status 2, before anything is
compiled: the library's :class:`~quadjax._base.validation.ValidationError` names a field, and
this module names the flag that set it. Results are written atomically and never into a
folder that already holds results unless ``--force``. The CLI is headless: it draws its
figures with matplotlib's Agg backend.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import os
import re
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import compiling, files
from quadjax._base.validation import ValidationError
from quadjax.analysis import (
    comparison,
    distributed,
    elasticities,
    falsification,
    reliability,
    sweep,
    tuning,
)
from quadjax.analysis.battery_flight import flight_time
from quadjax.analysis.sampling import HELD_OUT_SEED
from quadjax.app import api, inputs, reports
from quadjax.loop import disturbance, metrics
from quadjax.loop.metrics import t_window
from quadjax.loop.scenarios import SCENARIOS, get_scenario
from quadjax.models import battery_presets, discharge
from quadjax.models.controllers import CONTROLLERS
from quadjax.params import (
    ROTOR_TAU_TYPICAL,
    SENSOR_PERIOD_TYPICAL,
    SENSOR_STD_TYPICAL,
    BatteryExtraction,
    Integrator,
    ObserverXY,
    Realism,
)  # fmt: skip

# library field -> the flag that sets it, where the names differ
FLAG_OF_FIELD = {"names": "--tune", "base_seed": "--seed", "count": "--seeds"}
_NUMBERS = ", ".join(map(str, SCENARIOS))


def _values(enum_type) -> tuple:
    return tuple(e.value for e in enum_type)


# the spec fields each command takes from its flags
SWEEP_FIELDS = ("count", "inertia_spread", "mass_spread", "base_seed", "envelope")
ADVERSARY_FIELDS = ("count", "steps", "radius", "margin")
WORST_CASE_FIELDS = ("margin", "beta", "around", "radius", "inertia_spread", "mass_spread",
                     "budget", "starts", "seed")  # fmt: skip
SENSITIVITY_FIELDS = ("metric", "count", "inertia_spread", "mass_spread", "seed")
FAILURE_FIELDS = ("event", "method", "flights", "inertia_spread", "mass_spread", "seed")
TUNE_FIELDS = (
    "steps",
    "batch",
    "base_seed",
    "names",
    "lr",
    "inertia_spread",
    "cvar",
    "val_every",
    "val_count",
    "val_duration",
    "method",
    "population",
    "sigma",
    "tail_count",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def format_lines(values: dict, per_line: int = 4) -> list[str]:
    """The CLI printout: ``name value unit`` for every metric, a few per line."""
    items = [f"controller {values['controller']}"]
    for spec in metrics.TABLE:
        v = values[spec.name]
        if v is None:
            text = "n/a"
        elif spec.kind is bool:
            text = str(v)
        else:
            text = f"{v:.4g} {spec.unit}".rstrip()
        items.append(f"{spec.name} {text}")
    return ["  " + ", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)]


def _flag_of(field: dataclasses.Field) -> str:
    return field.metadata.get("flag") or "--" + field.name.replace("_", "-")


def _flags(p, spec_type, *names, prefix: str = "", **defaults):
    """Flags for the fields ``names`` of the spec dataclass ``spec_type``, their defaults,
    types, choices and help taken from the fields (:func:`quadjax._base.validation.spec_field`);
    ``defaults`` overrides a default for this command; the parsed value is ``prefix +
    name``."""
    fields = {f.name: f for f in dataclasses.fields(spec_type)}
    for name in names:
        f = fields[name]
        meta = f.metadata
        default = defaults.get(name, f.default)
        kind = meta.get("type") or type(f.default)  # the field's, whatever this default
        if kind is bool:
            p.add_argument(_flag_of(f), action="store_true", help=meta["help"])
            continue
        p.add_argument(_flag_of(f), dest=prefix + name, type=kind, default=default,
                       choices=meta.get("choices"), help=meta["help"])  # fmt: skip


def _spec_kwargs(a, *names, prefix: str = "") -> dict:
    """The parsed values of the flags :func:`_flags` made for ``names``."""
    return {n: getattr(a, prefix + n) for n in names}


#: The commands whose loops are compiled whole (compiling.WHOLE_LOOPS_FLAG, every loop
#: below 1 GB): the sweeps. Gradients compile 2-2.5x slower with it, as their loops of
#: blocks go whole too: tuning's steps ran 1.8-2x faster, but the README's tuning run took
#: 46 s against 39 s (its first step 26 s against 10 s), and the searches (worst-case,
#: failure-prob) 38 against 25 s and 26 against 18 s in small runs. So the searches go
#: without, and the tuning command takes its loops of steps alone (:func:`_tune_loops_flag`).
#: A single flight (simulate) gained nothing (docs/results.md, Performance).
WHOLE_LOOP_COMMANDS = ("sweep", "compare")

#: ... and only a sweep of at least this many flight-steps: whole loops compile 0.2-0.9 s
#: longer and save 12-50 % of the flights' time, which repays that from about 2 s of
#: flights (a 64-flight sweep of 10 s flies in 0.10 s whole against 0.14 s, and finishes
#: sooner without). The README's sweep has 60 M.
WHOLE_LOOPS_MIN_FLIGHT_STEPS = 20_000_000


def _whole_loops_pay(a) -> bool:
    """Whether command ``a`` (parsed, not yet validated) compiles its loops whole: a sweep
    or compare of at least :data:`WHOLE_LOOPS_MIN_FLIGHT_STEPS` (one sweep's flights
    times their steps). Bad values say no here and fail in the command's own checks."""
    if a.command not in WHOLE_LOOP_COMMANDS:
        return False
    try:
        config = get_scenario(getattr(a, "scenario", 2)).config
        steps = (a.duration or config.duration) / config.dt
        return a.count * steps >= WHOLE_LOOPS_MIN_FLIGHT_STEPS
    except (TypeError, ValueError, ValidationError):
        return False


def _expose_cpu_cores():
    """On CPU, expose every core as a JAX device unless the user configured XLA already.

    Only before JAX creates its backend (the first computation); after it the devices are
    fixed, and ``main()`` called in a session that has computed already (a notebook, the
    tests) leaves XLA_FLAGS alone, for the commands that session starts later too. In a
    session that has not, the whole session gets one device per core, as a CLI process."""
    if compiling.backend_started():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and not os.environ.get("JAX_PLATFORMS"):
        n = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _compilation_cache() -> Path | None:
    """Keep compiled flights between commands: JAX's persistent compilation cache in the
    user's cache folder (``$XDG_CACHE_HOME/quadjax/jax``, by default under ``~/.cache``),
    unless ``JAX_COMPILATION_CACHE_DIR`` names another (JAX reads it itself) or
    ``QUADJAX_CACHE=off``. A command's second run then skips XLA's compilation; the flight
    is still traced. An unwritable folder leaves the cache off, and a cache entry that
    cannot be read or written (a full disk) is JAX's loss alone, not a warning: the
    command's own errors stay one line. Returns the folder used."""
    warnings.filterwarnings("ignore", "Error (reading|writing) persistent compilation cache")
    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or \
            os.environ.get("QUADJAX_CACHE", "").strip().lower() in ("off", "0", "no", "false"):  # fmt: skip
        return None
    path = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "quadjax" / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # every compilation, not only those over JAX's default second: a sweep's few small
    # eager ones cost about 0.1 s each to compile and a few ms to load
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def _common(p, scenario_default: int, scenario_list: bool = False):
    if scenario_list:
        p.add_argument("--scenario", type=_scenario_list, default=(scenario_default,),
                       help=f"paper scenario(s): one of {_NUMBERS}, or a list (2,3: their "
                       "mixture)")  # fmt: skip
    else:
        p.add_argument("--scenario", type=int, choices=SCENARIOS, default=scenario_default,
                       help="paper scenario")  # fmt: skip
    p.add_argument(
        "--duration", type=float, default=None, help="flight length [s] (the scenario's)"
    )
    p.add_argument("--controller", choices=tuple(CONTROLLERS), default="afbc",
                   help="the controller in the loop")  # fmt: skip
    p.add_argument(
        "--gains", default=None, help="JSON file with any subset of the controller's gains"
    )
    p.add_argument(
        "--observer-xy", choices=_values(ObserverXY), default=ObserverXY.VIRTUAL.value,
        help="observer x/y channels: virtual (the paper's Eq 37, u5/u6) or thrust "
        "(the thrust expression at the estimated attitude)",
    )  # fmt: skip
    p.add_argument("--battery", default="paper", metavar="PRESET|FILE",
                   help=f"pack: a preset ({', '.join(battery_presets.PRESETS)}) or a datasheet JSON file")  # fmt: skip
    _extraction(p)
    p.add_argument("--voltage-sag", action="store_true",
                   help="rotor-force limit scales with (V / V_full)^2")  # fmt: skip
    p.add_argument(
        "--sensor-noise", nargs="?", const="typical", default=None, metavar="FILE",
        help="Gaussian noise on the measured pose, held at the sensor's rate: the cited defaults (phi, theta, psi "
        f"{SENSOR_STD_TYPICAL[0]:g} rad; z, x, y {SENSOR_STD_TYPICAL[3]:g} m, held "
        f"{SENSOR_PERIOD_TYPICAL:g} s), or a JSON file of per-channel standard deviations and "
        "period",
    )  # fmt: skip
    p.add_argument(
        "--rotor-tau", type=float, default=None, metavar="SECONDS",
        help=f"first-order rotor lag with this time constant (typical: {ROTOR_TAU_TYPICAL:g} s)",
    )  # fmt: skip
    p.add_argument("--out", default=None, help="output folder (default: a new one under runs/)")
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")


def _scenario_list(text: str) -> tuple:
    try:
        numbers = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        numbers = ()
    if not numbers or len(set(numbers)) != len(numbers) or not set(numbers) <= set(SCENARIOS):
        raise argparse.ArgumentTypeError(f"{text!r}: expected one of {_NUMBERS}, or a list like "
                                         "2,3")  # fmt: skip
    return numbers


def _extraction(p):
    p.add_argument(
        "--battery-extraction", choices=_values(BatteryExtraction),
        default=BatteryExtraction.MATLAB.value,
        help="E0, K from the datasheet: matlab (Tremblay-Dessaint 2009) or zero_current",
    )  # fmt: skip


def _realism(a) -> Realism:
    """The sensor noise and rotor lag of ``--sensor-noise`` and ``--rotor-tau``."""
    r = Realism()
    if a.sensor_noise not in (None, "typical"):
        r = inputs.load_sensor_noise(a.sensor_noise)
    if a.rotor_tau is not None:
        r = r._replace(rotor_tau=a.rotor_tau)
    return r


def _build(a, number: int | None = None, **extra):
    """Scenario ``number`` (default ``--scenario``) with the common flags."""
    number = a.scenario if number is None else number
    base = get_scenario(number).params  # validates the scenario number
    params = base._replace(battery=inputs.battery_preset_or_file(a.battery), realism=_realism(a))
    gains = inputs.load_gains(a.gains, a.controller) if a.gains else None
    return api.build(
        number, duration=a.duration, gains=gains, params=params, controller=a.controller,
        observer_xy=a.observer_xy, battery_extraction=a.battery_extraction,
        voltage_sag=a.voltage_sag, sensor_noise=a.sensor_noise is not None,
        rotor_lag=a.rotor_tau is not None, **extra,
    )  # fmt: skip


def _parser():
    top = _Parser(prog="quadjax", description=" ".join(__doc__.split("\n\n")[0].split()))
    sub = top.add_subparsers(dest="command", required=True, parser_class=_Parser)
    kw = {"formatter_class": argparse.ArgumentDefaultsHelpFormatter}

    s = sub.add_parser("simulate", help="one flight: trajectory.npz, figures, summary", **kw)
    _common(s, 1)
    s.add_argument("--dt", type=float, default=None, help="step [s] (the scenario's, 1e-3)")
    s.add_argument("--seed", type=int, default=0, help="gust seed (scenario 2)")
    s.add_argument("--integrator", choices=_values(Integrator), default=Integrator.EULER.value)
    s.add_argument("--until-empty", action="store_true",
                   help="also fly the reference repeatedly until the battery cut-off")  # fmt: skip
    s.add_argument("--animate", action="store_true",
                   help="also write animation.gif, a 3-D animation of the flight")  # fmt: skip
    s.add_argument("--replay", default=None, metavar="WORST.NPZ",
                   help="fly a worst case again (quadjax worst-case): its disturbance and, "
                   "from the worst.json beside it, its flight settings")  # fmt: skip

    w = sub.add_parser("sweep", help="Monte-Carlo sweep: metrics.csv, summary.json, figures", **kw)
    _common(w, 2)
    _flags(w, sweep.SweepSpec, *SWEEP_FIELDS[:-1])
    w.add_argument("--chunk", type=int, default=None,
                   help="trajectories per compiled batch (default: 512 a device on CPU, "
                        "at most a quarter of the free memory)")  # fmt: skip
    _flags(w, sweep.SweepSpec, "envelope", envelope=32)
    w.add_argument("--resume", action="store_true", help="reuse the finished chunks in --out")
    w.add_argument("--processes", default="1",
                   help="local processes joined by jax.distributed, each with cores / N "
                   "devices, or 'auto' (default: 1)")  # fmt: skip
    w.add_argument("--cluster", action="store_true",
                   help="join a cluster launcher's processes (srun; jax.distributed reads SLURM)")  # fmt: skip

    t = sub.add_parser("tune", help="tune gains (adam, CMA-ES or random search): gains.json, "
                       "history.csv, summary.json, loss.png", **kw)  # fmt: skip
    _common(t, 2, scenario_list=True)
    _flags(t, tuning.TuneSpec, *TUNE_FIELDS, tail_count=None)  # None: from --adversarial
    t.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in --out from its checkpoint")  # fmt: skip
    t.add_argument("--adversarial", action="store_true",
                   help="train on hardened flights too: the batch's worst flights climbed by "
                   "gradient toward a flip (adam only; docs/robustness.md)")  # fmt: skip
    _flags(t, tuning.Adversary, *ADVERSARY_FIELDS, prefix="adversary_")

    wc = sub.add_parser(
        "worst-case", help="the disturbance (gusts, sensor noise, inertia and mass factors) "
        "that drives a failure margin highest, by gradient: worst.npz, worst.json, "
        "comparison.csv, figures", **kw,
    )  # fmt: skip
    _common(wc, 2)
    _flags(wc, falsification.WorstCaseSpec, *WORST_CASE_FIELDS)
    wc.add_argument("--random", default="1", metavar="MULTIPLES",
                    help="also fly random sweeps of these multiples of the budget (seed "
                    "--seed, as quadjax sweep flies them), comma-separated; 0: none")  # fmt: skip

    se = sub.add_parser(
        "sensitivity", help="elasticities of a metric to every plant parameter, gain and "
        "disturbance scale over a batch of flights: sensitivity.csv, summary.json, tornado.png",
        **kw,
    )  # fmt: skip
    _common(se, 2)
    _flags(se, elasticities.SensitivitySpec, *SENSITIVITY_FIELDS)

    fp = sub.add_parser(
        "failure-prob", help="the probability of a failure event under the sweep's "
        "distribution, with a 95 %% interval: auto (plain Monte Carlo where a pilot sees "
        "enough failures, subset simulation otherwise); form and is estimate only the "
        "failure mode around the design point: summary.json, estimate.png, worst.npz", **kw,
    )  # fmt: skip
    _common(fp, 2)
    _flags(fp, reliability.FailureSpec, *FAILURE_FIELDS)
    fp.add_argument("--resume", action="store_true",
                    help="mc: reuse the finished sweep chunks in --out")  # fmt: skip

    c = sub.add_parser(
        "compare", help="every controller on the same sweep of scenario 2 and on scenario 3: "
        "compare.csv, summary.json, figures", **kw,
    )  # fmt: skip
    c.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated names")
    _flags(c, sweep.SweepSpec, "count", count=1000)
    c.add_argument("--duration", type=float, default=None, help="scenario 2 flight length [s] (60)")
    _flags(c, sweep.SweepSpec, "inertia_spread", "base_seed", base_seed=HELD_OUT_SEED)
    c.add_argument("--tuned-dir", default=None, metavar="DIR",
                   help="also compare the gains in DIR/<controller>/gains.json (from quadjax tune)")  # fmt: skip
    c.add_argument("--envelope", type=int, default=64, help="flights in the p95 envelope")
    c.add_argument("--out", default=None, help="output folder (default: a new one under runs/)")
    c.add_argument("--force", action="store_true", help="overwrite results already in --out")

    b = sub.add_parser(
        "battery", help="discharge the pack alone at constant current or power to its cut-off", **kw
    )
    src = b.add_mutually_exclusive_group()
    src.add_argument("--preset", choices=tuple(battery_presets.PRESETS), default=None,
                     help="a named pack (default: paper)")  # fmt: skip
    src.add_argument("--params", default=None, metavar="FILE", help="a datasheet JSON file")
    load = b.add_mutually_exclusive_group(required=True)
    load.add_argument("--current", type=float, default=None, help="constant current [A]")
    load.add_argument("--power", type=float, default=None, help="constant rotor power [W]")
    _extraction(b)
    b.add_argument("--dt", type=float, default=1.0, help="step [s]")
    b.add_argument("--max-hours", type=float, default=48.0, help="give up after this")
    b.add_argument("--out", default=None, help="write discharge.csv, summary.json, discharge.png")
    b.add_argument("--force", action="store_true", help="overwrite results already in --out")
    return top


def _hold(a, out: Path, fields: dict):
    """Lock ``out`` until the command returns (a second command on it is refused) and record
    in its run.json what it holds (a resume of another spec is refused):
    :func:`quadjax._base.files.lock_folder`, :func:`quadjax._base.files.claim_folder`."""
    a.stack.enter_context(files.lock_folder(out))
    files.claim_folder(out, a.command, fields, resume=getattr(a, "resume", False), force=a.force)


def _replay(path) -> tuple:
    """A worst case's scenario, disturbance and recorded margin (worst.npz and the
    worst.json beside it)."""
    path = Path(path)
    info = inputs.read_json(path.with_suffix(".json"), "worst case")
    try:
        with np.load(path) as z:
            leaves = {k: jnp.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as e:
        raise ValidationError(f"replay file {path}: cannot read ({e})", "replay") from None
    sc = api.from_settings(info.get("flight", {}), f"worst case {path}")
    d = disturbance.Disturbance(*(leaves.get(n) for n in disturbance.Disturbance._fields))
    if d.factors is None:
        raise ValidationError(f"replay file {path}: no factors", "replay")
    return sc, d, info


def cmd_simulate(a) -> int:
    replayed = None
    if a.replay:
        sc, d, replayed = _replay(a.replay)
        sc = api.build(sc, record_every=None)
    else:
        sc, d = _build(a, dt=a.dt, integrator=a.integrator), None
    out = files.prepare_out(a.out, f"runs/scenario{sc.number}", a.force)
    _hold(a, out, {"scenario": sweep.describe(sc), "seed": a.seed, "replay": a.replay})
    flight = api.simulate(sc, seed=a.seed, disturbance=d)
    summary = {"scenario": sc.number, "seed": flight.seed, "controller": sc.config.controller,
               "observer_xy": sc.config.observer_xy.value, "battery": a.battery,
               "duration": sc.config.duration, "dt": sc.config.dt,
               "metrics": flight.summary()}  # fmt: skip
    if a.until_empty:
        summary.update(flight_time(sc, seed=a.seed))  # flight_time_s, ... beside the metrics
    files.write_npz(out / "trajectory.npz", **flight.arrays())
    api.plot_flight(flight, out)
    if a.animate:
        from quadjax.app.explorer import animate  # deferred: the animation loads matplotlib

        animate(flight, out / "animation.gif")
    files.write_json(out / "summary.json", summary)
    cfg = sc.config
    what = f"replay of {a.replay}" if a.replay else f"seed {a.seed}"
    print(f"quadjax: scenario {sc.number} ({sc.title}), {cfg.controller}, {cfg.duration:g} s at "
          f"dt = {cfg.dt:g} s, {what}; errors and means for t >= {t_window(cfg):g} s")  # fmt: skip
    print("\n".join(format_lines(summary["metrics"])))
    if replayed is not None:
        name = replayed["margin_name"]
        again = float(falsification.MARGINS[name].of(flight.metrics))
        summary["replay"] = {"file": str(a.replay), "margin_name": name, "margin": again,
                             "recorded_margin": replayed["margin"],
                             "diverged": bool(flight.metrics.diverged)}  # fmt: skip
        files.write_json(out / "summary.json", summary)
        rec = replayed["margin"]
        rec = "diverged" if rec is None else f"{rec:.6g}"
        print(f"  replay of {a.replay}: {name} {again:.6g} (recorded {rec}), "
              f"diverged {bool(flight.metrics.diverged)}")  # fmt: skip
    if a.until_empty:
        print(f"  flight time to cut-off: {summary['flight_time_s'] / 60:.1f} min simulated, "
              f"{summary['flight_time_estimate_s'] / 60:.1f} min estimated from the SOC slope")  # fmt: skip
    print(f"  wrote {out}/trajectory.npz, summary.json and figures"
          f"{' and animation.gif' if a.animate else ''}")  # fmt: skip
    return 0


def _cores() -> int:
    """CPU cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _processes(value: str) -> int:
    """``--processes``: 'auto' or 1 .. the cores (each local process needs a core as its
    device)."""
    if value == "auto":
        return distributed.AUTO_PROCESSES
    cores = _cores()
    try:
        n = int(value)
    except ValueError:
        n = 0
    if not 1 <= n <= cores:
        raise ValidationError(f"processes = {value!r}: this machine has {cores} CPU core(s) "
                              f"and each process needs one as its device: expected an integer "
                              f"in [1, {cores}] or 'auto'", "processes")  # fmt: skip
    return n


def _without(argv: list[str], flag: str, takes_value: bool) -> list[str]:
    """``argv`` with ``flag`` (and its value) removed, in both ``--f v`` and ``--f=v`` forms."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == flag:
            skip = takes_value
        elif not arg.startswith(flag + "="):
            out.append(arg)
    return out


def _sweep_fields(sc, spec) -> dict:
    """What determines a sweep's results (a folder's ``run.json``)."""
    return {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc),
            "dtype": str(np.dtype(jnp.result_type(float)))}  # fmt: skip


def cmd_sweep(a) -> int:
    n_proc = _processes(a.processes)  # before anything is built: a machine-bound range
    sc = _build(a)
    spec = sweep.SweepSpec(**_spec_kwargs(a, *SWEEP_FIELDS))
    if a.resume and a.out is None:
        raise ValidationError("resume needs out (the folder of the interrupted sweep)", "out")
    if a.cluster and n_proc > 1:
        raise ValidationError("processes: a cluster launcher starts the processes (give "
                              "--processes 1 with --cluster)", "processes")  # fmt: skip
    worker = distributed.launched_locally()
    if (worker or a.cluster) and a.out is None:
        raise ValidationError("a sweep over several processes needs out, the folder they "
                              "share", "out")  # fmt: skip
    writer = distributed.is_writer() if worker or a.cluster else True
    if worker:  # the launcher holds the folder: it has prepared, claimed and locked it
        return _sweep_run(a, sc, spec, Path(a.out), writer)
    out = (
        files.prepare_out(a.out, f"runs/sweep{a.scenario}", a.force or a.resume)
        if writer
        else Path(a.out)
    )
    if not writer:
        return _sweep_run(a, sc, spec, out, writer)
    _hold(a, out, _sweep_fields(sc, spec))
    if n_proc > 1:  # start the workers: every one of them runs this command
        argv = _without(_without(a.argv, "--processes", True), "--out", True)
        print(f"quadjax sweep: {n_proc} local processes joined by jax.distributed -> {out}")
        return distributed.launch_local(argv + ["--out", str(out)], n_proc)
    return _sweep_run(a, sc, spec, out, writer)


def _sweep_run(a, sc, spec, out: Path, writer: bool) -> int:
    if not writer:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - the other processes stay quiet
    print(f"quadjax sweep: scenario {a.scenario}, {a.controller}, {spec.count} trajectories, "
          f"inertia spread {spec.inertia_spread:g}, {sc.config.duration:g} s -> {out}")  # fmt: skip
    try:
        # the report's figures are loaded while the chunk compiles (compiling.compile_beside)
        result = sweep.run_sweep(sc, spec, chunk=a.chunk, out=out, resume=a.resume,
                                 progress=writer, while_compiling=compiling.importer(
                                     "quadjax.app.plotting") if writer else None)  # fmt: skip
    except KeyboardInterrupt:
        sys.stderr.write(
            f"\nquadjax sweep: interrupted; finished chunks are saved in {out}/chunks. "
            f"Resume with the same command plus --resume --out {out}\n"
        )
        return 130
    if not writer:
        return 0
    _freeze_heap(a)  # before the figures (and again, for what they made, before the exit)
    reports.write_sweep(out, result)
    s = result.summary
    print(f"  {s['count']} trajectories, {s['diverged']} diverged; over the healthy ones:")
    for spec_m in metrics.TABLE:
        st = s["metrics"].get(spec_m.name)
        if st and spec_m.kind is float:
            print(f"  {spec_m.name:>15} [{spec_m.unit}]: mean {st['mean']:.4g}  p5 {st['p5']:.4g}"
                  f"  p50 {st['p50']:.4g}  p95 {st['p95']:.4g}  max {st['max']:.4g}")  # fmt: skip
    perf = s["performance"]
    if perf["traj_steps_per_s"]:
        print(f"  {perf['traj_steps_per_s'] / 1e6:.2f} M trajectory-steps/s steady state, compile "
              f"{perf['compile_s']:.1f} s, wall {perf['wall_s']:.1f} s on "
              f"{len(perf['devices'])} device(s)")  # fmt: skip
    print(f"  wrote {out}/metrics.csv, summary.json and figures")
    return 0


def _tune_spec(a) -> tuning.TuneSpec:
    """The :class:`~quadjax.analysis.tuning.TuneSpec` of a parsed tuning command."""
    kw = _spec_kwargs(a, *TUNE_FIELDS)
    kw["names"] = tuple(n.strip() for n in a.names.split(",") if n.strip()) if a.names else None
    if a.adversarial:
        kw["adversary"] = tuning.Adversary(**_spec_kwargs(a, *ADVERSARY_FIELDS,
                                                           prefix="adversary_"))  # fmt: skip
    if kw["tail_count"] is None:
        kw["tail_count"] = tuning.TAIL_COUNT if a.adversarial else 0
    return tuning.TuneSpec(**kw)


def _tune_loops_flag(a) -> str | None:
    """For a tuning command by adam on the CPU (parsed, not yet validated): the XLA flag that
    compiles its gradient's loops of steps whole for the flights each device differentiates
    (:func:`quadjax._base.compiling.step_loops_flag`, with the devices :func:`_expose_cpu_cores`
    gives); None for other commands, and for an adversarial run, whose ascent
    differentiates a few flights (at the batch's threshold their loops of blocks would
    compile whole too, for LLVM's 15-20 s). Bad values say None here and fail in the
    command's own checks."""
    if a.command != "tune" or a.method != "adam" or a.adversarial:
        return None
    if os.environ.get("JAX_PLATFORMS", "cpu") != "cpu":
        return None
    try:
        spec = _tune_spec(a)
    except (TypeError, ValueError, ValidationError):
        return None
    found = re.search(
        r"xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", "")
    )
    n_devices = int(found.group(1)) if found else 1
    flights = tuning.driver.step_flights_per_device(spec, len(a.scenario), n_devices)
    return compiling.step_loops_flag(flights, 8 if jax.config.read("jax_enable_x64") else 4)


def cmd_tune(a) -> int:
    scs = [_build(a, n) for n in a.scenario]
    spec = _tune_spec(a)
    if a.resume and a.out is None:
        raise ValidationError("resume needs out (the folder of the interrupted run)", "out")
    label = ",".join(map(str, a.scenario))
    out = files.prepare_out(a.out, f"runs/tune{label.replace(',', '_')}", a.force or a.resume)
    started = (out / files.MANIFEST).exists()
    _hold(
        a,
        out,
        {"spec": reports.tune_spec_dict(spec), "scenarios": [sweep.describe(s) for s in scs]},
    )
    # a run of these options killed before its first step left no checkpoint: start over
    resume = a.resume and not (started and not (out / tuning.CHECKPOINT).exists())
    extra = [n for n, on in (("sensor noise", scs[0].config.sensor_noise),
                             ("rotor lag", scs[0].config.rotor_lag)) if on]  # fmt: skip
    print(f"quadjax tune: scenario {label}, {a.controller}, {a.method}, {spec.steps} steps of "
          f"{spec.batch} flights of {scs[0].config.duration:g} s"
          f"{' with ' + ' and '.join(extra) if extra else ''} -> {out}")  # fmt: skip
    try:
        result = tuning.tune(scs, spec, progress=True, checkpoint=out / tuning.CHECKPOINT,
                             resume=resume)  # fmt: skip
    except KeyboardInterrupt:
        sys.stderr.write(
            f"\nquadjax tune: interrupted; the last finished step is saved in "
            f"{out}/{tuning.CHECKPOINT}. Resume with the same command plus --resume --out {out}\n"
        )
        return 130
    reports.write_tune(out, result, spec, scs[0], command=" ".join(["quadjax", *a.argv]))
    first = result.history[0]["val_loss"]
    best = result.best_score
    print(f"  validation score (mean position rms [m]): starting gains {first:.4f}, best "
          f"{best:.4f} at step {result.best_step}")  # fmt: skip
    how = ", LLVM -O1 for a short run" if result.quick_compile else ""
    ahead = (
        f" (compiled in it{how})"
        if result.traced_s is None
        else f" (traced and compiled beside the validation, in {result.traced_s:.1f} s{how})"
    )
    print(f"  first step {result.compile_s:.1f} s{ahead}, then "
          f"{result.step_s:.2f} s per step")  # fmt: skip
    for n in result.names:
        print(f"  {n}: {np.round(getattr(result.gains, n), 4).tolist()}")
    if result.order:
        r = np.round(result.order["ratio"], 2).tolist()
        print(f"  observer / loop pole-rate ratio per channel: {r} (bound "
              f"{np.round(result.order['bound'], 2).tolist()})")  # fmt: skip
    print(f"  wrote {out}/gains.json, history.csv, summary.json and loss.png")
    return 0


def _multiples(text: str) -> list:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = [-1.0]
    if not values or any(not (v >= 0) or v > 100 for v in values):
        raise ValidationError(f"random = {text!r}: expected multiples in [0, 100], "
                              "comma-separated (0: no random sweep)", "random")  # fmt: skip
    return [v for v in values if v > 0]


def cmd_worst_case(a) -> int:
    multiples = _multiples(a.random)
    spec = falsification.WorstCaseSpec(**_spec_kwargs(a, *WORST_CASE_FIELDS))
    sc = _build(a)
    out = files.prepare_out(a.out, f"runs/worst{a.scenario}", a.force)
    _hold(a, out, {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc),
                   "random": multiples})  # fmt: skip
    unit = falsification.MARGINS[a.margin].unit
    ball = (f"the ball ||u|| <= {spec.beta:g}" if spec.around == "origin" else
            f"||u - u_start|| <= {spec.radius:g} around the random batch's worst flights")  # fmt: skip
    print(f"quadjax worst-case: scenario {sc.number}, {sc.config.controller}, "
          f"{sc.config.duration:g} s flights, max {a.margin} inside the box (spread "
          f"{spec.inertia_spread:g}) and {ball}; the worst flight found, no probability "
          f"(quadjax failure-prob gives that), {spec.budget} flights -> {out}")  # fmt: skip
    found = api.worst_case(sc, spec, progress=True)
    baselines = []
    for m in multiples:
        b = falsification.random_worst(sc, spec, max(1, int(round(m * spec.budget))), spec.seed)
        baselines.append({**b, "multiple": m})
    flight = api.simulate(sc, disturbance=found.disturbance)  # recorded, for the figures
    reports.write_worst_case(
        out, found, spec, flight, baselines, command=" ".join(["quadjax", *a.argv])
    )
    print(f"  worst {a.margin}: {found.margin:.5g} {unit}{' (diverged)' if found.diverged else ''}"
          f" at ||u|| = {found.norm:.3g} (push {found.push:.3g}), factors "
          f"{np.round(np.asarray(found.disturbance.factors), 3).tolist()}; {found.flights} flights "
          f"in {found.wall_s:.1f} s (compile {found.compile_s:.1f} s)")  # fmt: skip
    for b in baselines:
        print(f"  random x{b['multiple']:g}: worst {b['worst']:.5g} {unit} of {b['flights']} "
              f"flights ({b['diverged']} diverged) in {b['wall_s']:.1f} s")  # fmt: skip
    print(f"  wrote {out}/worst.npz, worst.json, comparison.csv and figures; replay it with "
          f"quadjax simulate --replay {out}/worst.npz")  # fmt: skip
    return 0


def cmd_sensitivity(a) -> int:
    spec = elasticities.SensitivitySpec(**_spec_kwargs(a, *SENSITIVITY_FIELDS))
    sc = _build(a)
    out = files.prepare_out(a.out, f"runs/sensitivity{a.scenario}", a.force)
    _hold(a, out, {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc)})
    print(f"quadjax sensitivity: scenario {sc.number}, {sc.config.controller}, d log {a.metric} "
          f"/ d log parameter over {spec.count} flights of {sc.config.duration:g} s -> {out}")  # fmt: skip
    r = elasticities.sensitivity(sc, spec)
    reports.write_sensitivity(out, r, sc, command=" ".join(["quadjax", *a.argv]))
    print(f"  {r['used']} of {r['flights']} flights used (healthy, nonzero metric), "
          f"{r['wall_s']:.1f} s; the largest elasticities (mean, spread):")  # fmt: skip
    for row in r["rows"][:10]:
        print(f"  {row['parameter']:>22}: {row['mean']:+.3f} +- {row['std']:.3f}")
    print(f"  wrote {out}/sensitivity.csv, summary.json and tornado.png")
    return 0


def cmd_failure_prob(a) -> int:
    spec = reliability.FailureSpec(**_spec_kwargs(a, *FAILURE_FIELDS))
    if a.resume and a.out is None:
        raise ValidationError("resume needs out (the folder of the interrupted run)", "out")
    sc = _build(a)
    out = files.prepare_out(a.out, f"runs/failure{a.scenario}", a.force or a.resume)
    _hold(a, out, {"spec": dataclasses.asdict(spec), "scenario": sweep.describe(sc)})
    print(f"quadjax failure-prob: scenario {sc.number}, {sc.config.controller}, P({a.event}) by "
          f"{a.method} over {spec.flights} flights of {sc.config.duration:g} s -> {out}")  # fmt: skip
    r = reliability.failure_probability(sc, spec, progress=True, out=out, resume=a.resume)
    reports.write_failure_prob(out, r, sc, command=" ".join(["quadjax", *a.argv]))
    if r.get("reason"):
        print(f"  method {r['method']}: {r['reason']}")
    ci = ("no interval" if r["ci_high"] is None
          else f"95 % interval [{r['ci_low']:.3g}, {r['ci_high']:.3g}]")  # fmt: skip
    extra = f", beta {r['beta']:.3f}" if "beta" in r else ""
    extra += f", effective sample size {r['ess']:.0f}" if "ess" in r else ""
    if a.method in ("form", "is"):
        extra += " (the failure mode around the design point, not p: docs/robustness.md)"
    point = "no estimate" if r["p"] is None else f"p = {r['p']:.4g}"
    print(f"  {point}, {ci}; {r['flights']} flights{extra}, {r['wall_s']:.1f} s")
    also = ", worst.npz and worst.json" if r.get("worst") is not None else ""
    print(f"  wrote {out}/summary.json, estimate.png{also}")
    return 0


def cmd_compare(a) -> int:
    names = tuple(n.strip() for n in a.controllers.split(",") if n.strip())
    gains = {"default": {}}
    if a.tuned_dir:
        gains["tuned"] = {
            n: inputs.load_gains(Path(a.tuned_dir) / n / "gains.json", n) for n in names
        }
    out = files.prepare_out(a.out, "runs/compare", a.force)
    _hold(
        a,
        out,
        {
            k: getattr(a, k)
            for k in (
                "controllers",
                "count",
                "duration",
                "inertia_spread",
                "base_seed",
                "tuned_dir",
                "envelope",
            )
        },
    )
    print(f"quadjax compare: {', '.join(names)} ({', '.join(gains)} gains) on {a.count} draws of "
          f"scenario 2 and on scenario 3 -> {out}")  # fmt: skip
    result = comparison.compare(
        names, gains, count=a.count, duration=a.duration, inertia_spread=a.inertia_spread,
        base_seed=a.base_seed, envelope=a.envelope, progress=True,
    )  # fmt: skip
    reports.write_compare(out, result)
    print(
        f"  {'controller':>12} {'gains':>7} sc  diverged  pos rms p50/p95/max [m]   "
        "max err p95 [m]  max tilt [deg]  energy [J]"
    )
    for r in result.rows:
        print(f"  {r['controller']:>12} {r['gains']:>7} {r['scenario']:>2}  {r['diverged']:>4}/"
              f"{r['flights']:<4} {r['pos_rms_p50']:.3f} / {r['pos_rms_p95']:.3f} / "
              f"{r['pos_rms_max']:.3f}      {r['max_pos_err_p95']:.3f}        "
              f"{r['max_tilt_deg']:5.1f}      {r['energy_j_mean']:7.1f}")  # fmt: skip
    print(f"  wrote {out}/compare.csv, summary.json and figures")
    return 0


def cmd_battery(a) -> int:
    bp = inputs.load_battery(a.params) if a.params else battery_presets.PRESETS[a.preset or "paper"]
    name = a.params or a.preset or "paper"
    out = files.prepare_out(a.out, "", a.force) if a.out else None
    r = discharge.discharge_to_cutoff(  # checks its inputs before it compiles
        bp, current=a.current, power=a.power, extraction=a.battery_extraction, dt=a.dt,
        max_hours=a.max_hours,
    )  # fmt: skip
    load = f"{a.current:g} A" if a.current is not None else f"{a.power:g} W"
    t_cut = r["time_to_cutoff_s"]
    print(f"quadjax battery: {name}, {int(bp.series)}S{int(bp.parallel)}P, constant {load}, "
          f"{a.battery_extraction} extraction")  # fmt: skip
    if t_cut is None:
        print(f"  no cut-off within {a.max_hours:g} h; {r['energy_wh']:.3f} Wh delivered")
    else:
        print(f"  time to cut-off ({r['v_cutoff']:g} V): {t_cut:.1f} s ({t_cut / 60:.2f} min), "
              f"energy delivered {r['energy_wh']:.3f} Wh")  # fmt: skip
    if out is not None:
        settings = {"battery": name, "extraction": a.battery_extraction, "current_a": a.current,
                    "power_w": a.power, "dt_s": a.dt}  # fmt: skip
        reports.write_battery(out, r, bp, settings, f"{name}, {load}:")
        print(f"  wrote {out}/discharge.csv, summary.json and discharge.png")
    return 0


COMMANDS = {
    "simulate": cmd_simulate, "sweep": cmd_sweep, "tune": cmd_tune, "compare": cmd_compare,
    "battery": cmd_battery, "worst-case": cmd_worst_case, "sensitivity": cmd_sensitivity,
    "failure-prob": cmd_failure_prob,
}  # fmt: skip


def _message(e: ValidationError, parser_flags: set) -> str:
    """The library's message, prefixed with the flag that set the field it names."""
    parts = (e.field or "").split(" ")[0].split(".")
    # "seeds", "adversary.count" (--adversary-count), or "realism.rotor_tau" (--rotor-tau)
    for field in ("_".join(parts), parts[0], parts[-1]):
        flag = FLAG_OF_FIELD.get(field, "--" + field.replace("_", "-"))
        if flag in parser_flags:
            return f"{flag}: {e}"
    return str(e)


def _freeze_heap(a):
    """Leave every object made so far to Python's exit, not its cyclic collector, where the
    command runs as its own process (``quadjax ...``, ``python -m quadjax``): a caller of
    ``main(argv)``, such as the tests, keeps its collector as it was.

    After a command's flights the heap holds JAX's traced and compiled programs, hundreds
    of thousands of objects, and each full collection walks them all: while the report's
    figures are drawn, and once more as the interpreter exits. Frozen (``gc.freeze``), they
    are never walked again; the process ends soon after. Measured on the README's sweep at
    10 s, 2 cores: the exit 0.12-0.15 s against 0.38-0.56 s, the report 0.55-0.57 s against
    0.64-0.73 s (docs/results.md, Performance)."""
    if a.own_process:
        gc.freeze()


def main(argv=None) -> int:
    parser = _parser()
    own_process = argv is None  # the command line's: it exits when main returns
    argv = sys.argv[1:] if own_process else list(argv)
    a = parser.parse_args(argv)
    a.argv, a.own_process = argv, own_process
    if a.command in ("sweep", "tune", "compare", "worst-case", "sensitivity", "failure-prob"):
        _expose_cpu_cores()
    if _whole_loops_pay(a):
        compiling.whole_loops()
    elif (flag := _tune_loops_flag(a)) is not None:
        compiling.whole_loops(flag)
    os.environ.setdefault("MPLBACKEND", "Agg")  # headless figures
    _compilation_cache()
    sub = parser._subparsers._group_actions[0].choices[a.command]
    flags = {s for act in sub._actions for s in act.option_strings}
    try:
        with contextlib.ExitStack() as a.stack:  # what a command holds (its folder's lock)
            if a.command == "sweep":  # before JAX's first computation
                if not distributed.initialize_from_env() and a.cluster:
                    distributed.initialize_cluster()
            try:
                return COMMANDS[a.command](a)
            finally:
                _freeze_heap(a)
    except ValidationError as e:
        sys.stderr.write(f"quadjax {a.command}: error: {_message(e, flags)}\n")
        return 2
    except files.WriteError as e:  # disk full, file too large: nothing partial was left
        sys.stderr.write(f"quadjax {a.command}: error: {e.strerror}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"quadjax {a.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
