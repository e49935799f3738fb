"""The flight commands: simulate, sweep, tune, compare and battery, each parsing its flags
into a spec, running it and printing what it wrote."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import compiling, files
from quadjax._base.validation import ValidationError
from quadjax.analysis import (
    comparison,
    distributed,
    falsification,
    sweep,
    tuning,
)
from quadjax.analysis.battery_flight import flight_time
from quadjax.app import api, inputs, reports
from quadjax.app.cli.parser import SWEEP_FIELDS, _spec_kwargs, _tune_spec
from quadjax.app.cli.runtime import _processes, _without, freeze_heap
from quadjax.loop import disturbance, metrics
from quadjax.loop.metrics import t_window
from quadjax.loop.scenarios import get_scenario
from quadjax.models import battery_presets, discharge, vehicles
from quadjax.models.controllers import get_controller
from quadjax.params import Realism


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
    vehicle = inputs.vehicle_preset_or_file(a.vehicle)
    if a.gains == "similar":  # the defaults carried to the vehicle (docs/vehicles.md)
        gains = vehicles.similar_gains(get_controller(a.controller).gains(), vehicle)
    else:
        gains = inputs.load_gains(a.gains, a.controller) if a.gains else None
    return api.build(
        number, duration=a.duration, gains=gains, params=params, controller=a.controller,
        vehicle=vehicle,
        reference=inputs.reference_of(a.reference),
        observer_xy=a.observer_xy, battery_extraction=a.battery_extraction,
        voltage_sag=a.voltage_sag, sensor_noise=a.sensor_noise is not None,
        rotor_lag=a.rotor_tau is not None, **extra,
    )  # fmt: skip


def _hold(a, default: str, fields: dict, keep: tuple = ()) -> Path:
    """The folder the command writes to, held until it returns: locked (a second command
    on it is refused), its run.json recording what it holds (a resume of another spec is
    refused), and left as it was found unless the command succeeds
    (:class:`quadjax._base.files.RunFolder`; ``keep``: its resumable progress)."""
    a.folder = a.stack.enter_context(files.RunFolder(
        a.out, default, a.command, fields, force=a.force,
        resume=getattr(a, "resume", False), keep=keep,
    ))  # fmt: skip
    return a.folder.path


def _interrupted(a, saved: str) -> str:
    """What an interrupted command left: its progress to resume, or nothing."""
    f = a.folder
    if f.kept:
        return (f"{saved} in {f.target}. Resume with the same command plus --resume "
                f"--out {f.target}")  # fmt: skip
    return f"nothing was kept; {f.target} is as it was before the command"


def _replay(path) -> tuple:
    """A worst case's scenario, disturbance and recorded margin (worst.npz and the
    worst.json beside it). Every error names the file and blames ``--replay``."""
    path = Path(path)
    expected = ("expected a worst case's worst.npz, with its worst.json beside it (written by "
                "quadjax worst-case or failure-prob)")  # fmt: skip
    if path.suffix != ".npz":
        raise ValidationError(f"replay = {str(path)!r}: {expected}, not a "
                              f"{path.suffix or 'file without suffix'} file", "replay")  # fmt: skip
    if not path.is_file():
        raise ValidationError(f"replay = {str(path)!r}: no such file; {expected}", "replay")
    try:
        info = inputs.read_json(path.with_suffix(".json"), "worst case")
        if not isinstance(info, dict):
            raise ValidationError(f"worst case file {path.with_suffix('.json')}: expected a "
                                  f"JSON object, got {type(info).__name__}")  # fmt: skip
        try:
            with np.load(path) as z:
                leaves = {k: jnp.asarray(z[k]) for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValidationError(f"worst case file {path}: cannot read, not a complete npz "
                                  f"({e})") from None  # fmt: skip
        sc = api.from_settings(
            info.get("flight", {}), f"worst case file {path.with_suffix('.json')}"
        )
        if "factors" not in leaves:
            raise ValidationError(f"worst case file {path}: no factors")
        d = disturbance.from_arrays(leaves)
        margin = info.get("margin_name")
        if margin not in falsification.MARGINS:
            raise ValidationError(f"worst case file {path.with_suffix('.json')}: margin_name = "
                                  f"{margin!r}: expected one of {', '.join(falsification.MARGINS)}")  # fmt: skip
    except ValidationError as e:
        raise ValidationError(str(e), "replay") from None
    return sc, d, info


def cmd_simulate(a) -> int:
    replayed = None
    if a.replay:
        sc, d, replayed = _replay(a.replay)
        sc = api.build(sc, record_every=None)
    else:
        sc, d = _build(a, dt=a.dt, integrator=a.integrator), None
    fields = {"scenario": sweep.describe(sc), "seed": a.seed, "replay": a.replay}
    api.check_recording(sc.config)  # before the folder is taken
    out = _hold(a, f"runs/scenario{sc.number}", fields)
    cfg = sc.config
    what = f"replay of {a.replay}" if a.replay else f"seed {a.seed}"
    long = f"; {cfg.n_steps:,} steps, which take a while" if cfg.n_steps > 10**6 else ""
    print(f"quadjax: scenario {sc.number} ({sc.title}), {cfg.controller}, {cfg.duration:g} s at "
          f"dt = {cfg.dt:g} s, {what}; errors and means for t >= {t_window(cfg):g} s{long}",
          flush=True)  # fmt: skip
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
        from quadjax.app.animation import animate  # deferred: the animation loads matplotlib

        animate(flight, out / "animation.gif")
    files.write_json(out / "summary.json", summary)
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
    if not writer:
        return _sweep_run(a, sc, spec, Path(a.out), writer)
    out = _hold(a, f"runs/sweep{a.scenario}", _sweep_fields(sc, spec), keep=(sweep.CHUNKS,))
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
        hold = jax.process_count() > 1 or spec.count <= sweep.HOLD_MAX_FLIGHTS
        result = sweep.run_sweep(sc, spec, chunk=a.chunk, save_every=a.save_every, out=out,
                                 resume=a.resume, hold=hold,
                                 progress=writer, while_compiling=compiling.importer(
                                     "quadjax.app.plotting") if writer else None)  # fmt: skip
    except KeyboardInterrupt:
        if writer:  # the folder's fate is known once the command has left it: at_exit
            a.at_exit = lambda: sys.stderr.write(
                f"\nquadjax sweep: interrupted; {_interrupted(a, 'finished chunks are saved')}\n"
            )
        return 130
    if not writer:
        return 0
    freeze_heap(a)  # before the figures (and again, for what they made, before the exit)
    reports.write_sweep(out, result, a.csv)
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
    if reports.writes_csv(s["count"], a.csv):
        print(f"  wrote {out}/metrics.csv, table.npz, summary.json and figures")
    else:
        print(f"  wrote {out}/table.npz, summary.json and figures; no metrics.csv for "
              f"{s['count']} flights (--csv yes writes it; quadjax.load_sweep reads the "
              "table)")  # fmt: skip
    return 0


def cmd_tune(a) -> int:
    scs = [_build(a, n) for n in a.scenario]
    spec = _tune_spec(a)
    if a.resume and a.out is None:
        raise ValidationError("resume needs out (the folder of the interrupted run)", "out")
    label = ",".join(map(str, a.scenario))
    started = a.out is not None and (Path(a.out) / files.MANIFEST).exists()
    fields = {"spec": reports.tune_spec_dict(spec), "scenarios": [sweep.describe(s) for s in scs]}
    out = _hold(a, f"runs/tune{label.replace(',', '_')}", fields, keep=(tuning.CHECKPOINT,))
    # a run of these options killed before its first step left no checkpoint: start over
    resume = a.resume and not (started and not (out / tuning.CHECKPOINT).exists())
    extra = [n for n, on in (("sensor noise", scs[0].config.sensor_noise),
                             ("rotor lag", scs[0].config.rotor_lag)) if on]  # fmt: skip
    ratio = vehicles.input_gains(scs[0].params.nominal) / vehicles.input_gains(
        vehicles.PRESETS["paper"]
    )
    if a.gains is None and a.controller == "afbc" and max(ratio.max(), 1 / ratio.min()) > 3:
        print(f"quadjax tune: note: this vehicle answers up to {max(ratio.max(), 1 / ratio.min()):.0f} "
              "times as strongly (or weakly) as the paper's to the AFBC's inputs; "
              "--gains similar starts from the paper's gains carried to it (docs/vehicles.md)")  # fmt: skip
    print(f"quadjax tune: scenario {label}, {a.controller}, {a.method}, {spec.steps} steps of "
          f"{spec.batch} flights of {scs[0].config.duration:g} s"
          f"{' with ' + ' and '.join(extra) if extra else ''} -> {out}")  # fmt: skip
    try:
        # the report's figures are loaded while the first gradient compiles
        result = tuning.tune(scs, spec, progress=True, checkpoint=out / tuning.CHECKPOINT,
                             resume=resume, meanwhile=compiling.importer("quadjax.app.plotting"))  # fmt: skip
    except KeyboardInterrupt:
        a.at_exit = lambda: sys.stderr.write(
            f"\nquadjax tune: interrupted; {_interrupted(a, 'the last finished step is saved')}\n"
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


def cmd_compare(a) -> int:
    names = tuple(n.strip() for n in a.controllers.split(",") if n.strip())
    comparison.check_compare(names, a.count, a.duration, a.inertia_spread, a.base_seed,
                             a.envelope)  # fmt: skip
    vehicle = inputs.vehicle_preset_or_file(a.vehicle)
    gains = {"default": {}}
    if a.tuned_dir:
        gains["tuned"] = {
            n: inputs.load_gains(Path(a.tuned_dir) / n / "gains.json", n) for n in names
        }
    out = _hold(
        a,
        "runs/compare",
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
        }
        | {"vehicle": vehicles.vehicle_to_dict(vehicle)},
    )
    print(f"quadjax compare: {', '.join(names)} ({', '.join(gains)} gains) on {a.count} draws of "
          f"scenario 2 and on scenario 3 -> {out}")  # fmt: skip
    result = comparison.compare(
        names, gains, count=a.count, duration=a.duration, inertia_spread=a.inertia_spread,
        base_seed=a.base_seed, envelope=a.envelope, vehicle=vehicle, progress=True,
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
    r = discharge.discharge_to_cutoff(  # checks its inputs before it compiles
        bp, current=a.current, power=a.power, extraction=a.battery_extraction, dt=a.dt,
        max_hours=a.max_hours,
    )  # fmt: skip
    load = f"{a.current:g} A" if a.current is not None else f"{a.power:g} W"
    t_cut = r["time_to_cutoff_s"]
    print(f"quadjax battery: {name}, {int(bp.series)}S{int(bp.parallel)}P, constant {load}, "  # pyright: ignore[reportArgumentType]
          f"{a.battery_extraction} extraction")  # fmt: skip
    if t_cut is None:
        print(f"  no cut-off within {a.max_hours:g} h; {r['energy_wh']:.3f} Wh delivered")
    else:
        print(f"  time to cut-off ({r['v_cutoff']:g} V): {t_cut:.1f} s ({t_cut / 60:.2f} min), "
              f"energy delivered {r['energy_wh']:.3f} Wh")  # fmt: skip
    if a.out is not None:
        settings = {"battery": name, "extraction": a.battery_extraction, "current_a": a.current,
                    "power_w": a.power, "dt_s": a.dt}  # fmt: skip
        out = _hold(a, a.out, settings)
        reports.write_battery(out, r, bp, settings, f"{name}, {load}:")
        print(f"  wrote {out}/discharge.csv, summary.json and discharge.png")
    return 0


def cmd_vehicle(a) -> int:
    """The presets, or one vehicle as the JSON file a user starts from."""
    if a.show is None:
        print("quadjax vehicle: presets (quadjax vehicle --show NAME prints one as a file):")
        for name, v in vehicles.PRESETS.items():
            print(f"  {name:>12}: m {v.m:g} kg, arm {v.l:g} m, inertia {v.ix:.3g} / {v.iy:.3g} / "
                  f"{v.iz:.3g} kg m^2, f_max {v.f_max:g} N per rotor "
                  f"(thrust / weight {4 * v.f_max / (v.m * v.g):.2f})")  # fmt: skip
        return 0
    v = inputs.vehicle_preset_or_file(a.show)
    print(json.dumps(vehicles.vehicle_to_dict(v), indent=2))
    return 0
