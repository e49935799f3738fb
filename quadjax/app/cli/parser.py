"""The command line's parser, built from the specs' fields (their defaults, types, choices
and help: :func:`quadjax._base.validation.spec_field`), and the flag that set a field."""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys

from quadjax._base.validation import ValidationError
from quadjax.analysis import (
    elasticities,
    falsification,
    reliability,
    sweep,
    tuning,
)
from quadjax.analysis.sampling import HELD_OUT_SEED
from quadjax.app.reports import CSV_MAX_ROWS
from quadjax.loop.scenarios import SCENARIOS
from quadjax.models import battery_presets, vehicles
from quadjax.models.controllers import CONTROLLERS
from quadjax.params import (
    ROTOR_TAU_TYPICAL,
    SENSOR_PERIOD_TYPICAL,
    SENSOR_STD_TYPICAL,
    BatteryExtraction,
    Integrator,
    ObserverXY,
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
                     "budget", "starts", "trials", "seed")  # fmt: skip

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
    """One line on bad input, and ``commands``: each command's parser (:func:`build_parser`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.commands: dict = {}

    def error(self, message):  # one line, exit 2, no usage dump
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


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
    _vehicle_flag(p)
    p.add_argument("--reference", default="scenario", metavar="scenario|hover|CSV",
                   help="what to track: the scenario's own path, hover (x = y = 0, z = 1 m), "
                   "or a waypoint CSV with the header t,x,y,z[,psi] (s, m, rad), joined by a "
                   "clamped cubic spline")  # fmt: skip
    p.add_argument("--controller", choices=tuple(CONTROLLERS), default="afbc",
                   help="the controller in the loop")  # fmt: skip
    p.add_argument(
        "--gains", default=None, metavar="FILE|similar",
        help="JSON file with any subset of the controller's gains, or similar: the defaults "
        "carried to --vehicle by dynamic similarity (the AFBC's input-unit gains scaled by "
        "the input-gain ratio; docs/vehicles.md)",
    )  # fmt: skip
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


#: One line on the command line's help.
DESCRIPTION = ("Command line: quadjax simulate | sweep | tune | compare | worst-case | "
               "sensitivity | failure-prob | battery | vehicle.")  # fmt: skip


def build_parser() -> _Parser:
    """The command line's parser; its ``commands`` maps each command to its own parser."""
    top = _Parser(prog="quadjax", description=DESCRIPTION)
    sub = top.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (text, add_flags) in COMMAND_FLAGS.items():
        p = sub.add_parser(name, help=text, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        add_flags(p)
        top.commands[name] = p
    return top


def flags_of(parser: argparse.ArgumentParser) -> set:
    """The flags a parser takes, read from its help."""
    return set(re.findall(r"--[a-z][a-z0-9-]*", parser.format_help()))


def _simulate_flags(p):
    _common(p, 1)
    p.add_argument("--dt", type=float, default=None, help="step [p] (the scenario'p, 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="gust seed (scenario 2)")
    p.add_argument("--integrator", choices=_values(Integrator), default=Integrator.EULER.value)
    p.add_argument("--until-empty", action="store_true",
                   help="also fly the reference repeatedly until the battery cut-off")  # fmt: skip
    p.add_argument("--animate", action="store_true",
                   help="also write animation.gif, a 3-D animation of the flight")  # fmt: skip
    p.add_argument("--replay", default=None, metavar="WORST.NPZ",
                   help="fly a worst case again (quadjax worst-case): its disturbance and, "
                   "from the worst.json beside it, its flight settings")  # fmt: skip


def _sweep_flags(p):
    _common(p, 2)
    _flags(p, sweep.SweepSpec, *SWEEP_FIELDS[:-1])
    p.add_argument("--chunk", type=int, default=None,
                   help="trajectories per compiled batch (default: 512 a device on CPU, "
                        "at most a quarter of the free memory)")  # fmt: skip
    p.add_argument("--save-every", type=int, default=None, metavar="FLIGHTS",
                   help="flights per saved file of finished chunks, rounded up to whole "
                        "chunks (default: about ten seconds of work)")  # fmt: skip
    _flags(p, sweep.SweepSpec, "envelope", envelope=32)
    p.add_argument("--csv", choices=("auto", "yes", "no"), default="auto",
                   help="write metrics.csv beside table.npz (auto: up to "
                        f"{CSV_MAX_ROWS:,} flights)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="reuse the finished chunks in --out")
    p.add_argument("--processes", default="1",
                   help="local processes joined by jax.distributed, each with cores / N "
                   "devices, or 'auto' (default: 1)")  # fmt: skip
    p.add_argument("--cluster", action="store_true",
                   help="join a cluster launcher's processes (srun; jax.distributed reads SLURM)")  # fmt: skip


def _tune_flags(p):
    _common(p, 2, scenario_list=True)
    _flags(p, tuning.TuneSpec, *TUNE_FIELDS, tail_count=None)  # None: from --adversarial
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in --out from its checkpoint")  # fmt: skip
    p.add_argument("--adversarial", action="store_true",
                   help="train on hardened flights too: the batch's worst flights climbed by "
                   "gradient toward a flip (adam only; docs/robustness.md)")  # fmt: skip
    _flags(p, tuning.Adversary, *ADVERSARY_FIELDS, prefix="adversary_")


def _worst_case_flags(p):
    _common(p, 2)
    _flags(p, falsification.WorstCaseSpec, *WORST_CASE_FIELDS)
    p.add_argument("--random", default="1", metavar="MULTIPLES",
                    help="also fly random sweeps of these multiples of the budget (seed "
                    "--seed, as quadjax sweep flies them), comma-separated; 0: none")  # fmt: skip


def _sensitivity_flags(p):
    _common(p, 2)
    _flags(p, elasticities.SensitivitySpec, *SENSITIVITY_FIELDS)


def _failure_prob_flags(p):
    _common(p, 2)
    _flags(p, reliability.FailureSpec, *FAILURE_FIELDS)
    p.add_argument("--resume", action="store_true",
                    help="continue the interrupted run in --out: auto and subset from their "
                    "last level or batch, mc from its finished chunks (form and is start over)")  # fmt: skip


def _vehicle_flag(p):
    p.add_argument("--vehicle", default="paper", metavar="PRESET|FILE",
                   help=f"the airframe: a preset ({', '.join(vehicles.PRESETS)}: the paper's "
                   "0.486 kg quad, the Crazyflie 2.x, a 1.5 kg 450 mm quad) or a JSON file of "
                   "PhysParams' fields (quadjax vehicle --show NAME prints one to start from)")  # fmt: skip


def _vehicle_command_flags(p):
    p.add_argument("--show", default=None, metavar="PRESET|FILE",
                   help="print a preset (or a checked file) as a vehicle file")  # fmt: skip


def _compare_flags(p):
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated names")
    _vehicle_flag(p)
    _flags(p, sweep.SweepSpec, "count", count=1000)
    p.add_argument("--duration", type=float, default=None, help="scenario 2 flight length [s] (60)")
    _flags(p, sweep.SweepSpec, "inertia_spread", "base_seed", base_seed=HELD_OUT_SEED)
    p.add_argument("--tuned-dir", default=None, metavar="DIR",
                   help="also compare the gains in DIR/<controller>/gains.json (from quadjax tune)")  # fmt: skip
    p.add_argument("--envelope", type=int, default=64, help="flights in the p95 envelope")
    p.add_argument("--out", default=None, help="output folder (default: a new one under runs/)")
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")


def _battery_flags(p):
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", choices=tuple(battery_presets.PRESETS), default=None,
                     help="a named pack (default: paper)")  # fmt: skip
    src.add_argument("--params", default=None, metavar="FILE", help="a datasheet JSON file")
    load = p.add_mutually_exclusive_group(required=True)
    load.add_argument("--current", type=float, default=None, help="constant current [A]")
    load.add_argument("--power", type=float, default=None, help="constant rotor power [W]")
    _extraction(p)
    p.add_argument("--dt", type=float, default=1.0, help="step [s]")
    p.add_argument("--max-hours", type=float, default=48.0, help="give up after this")
    p.add_argument("--out", default=None, help="write discharge.csv, summary.json, discharge.png")
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")


COMMAND_FLAGS = {
    "simulate": ("one flight: trajectory.npz, figures, summary", _simulate_flags),
    "sweep": ("Monte-Carlo sweep: metrics.csv, summary.json, figures", _sweep_flags),
    "tune": ("tune gains (adam, CMA-ES or random search): gains.json, "
                       "history.csv, summary.json, loss.png", _tune_flags),
    "worst-case": ("the disturbance (gusts, sensor noise, inertia and mass factors) "
        "that drives a failure margin highest, by gradient: worst.npz, worst.json, "
        "comparison.csv, figures", _worst_case_flags),
    "sensitivity": ("elasticities of a metric to every plant parameter, gain and "
        "disturbance scale over a batch of flights: sensitivity.csv, summary.json, tornado.png", _sensitivity_flags),
    "failure-prob": ("the probability of a failure event under the sweep's "
        "distribution, with a 95 %% interval: auto (plain Monte Carlo where a pilot sees "
        "enough failures, subset simulation otherwise); form and is estimate only the "
        "failure mode around the design point: summary.json, estimate.png, worst.npz", _failure_prob_flags),
    "compare": ("every controller on the same sweep of scenario 2 and on scenario 3: "
        "compare.csv, summary.json, figures", _compare_flags),
    "battery": ("discharge the pack alone at constant current or power to its cut-off", _battery_flags),
    "vehicle": ("the vehicle presets, or one as a vehicle file (--show)", _vehicle_command_flags),
}  # fmt: skip


def flag_message(e: ValidationError, parser_flags: set) -> str:
    """The library's message, prefixed with the flag that set the field it names."""
    parts = (e.field or "").split(" ")[0].split(".")
    # "seeds", "adversary.count" (--adversary-count), or "realism.rotor_tau" (--rotor-tau)
    for field in ("_".join(parts), parts[0], parts[-1]):
        flag = FLAG_OF_FIELD.get(field, "--" + field.replace("_", "-"))
        if flag in parser_flags:
            return f"{flag}: {e}"
    return str(e)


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
