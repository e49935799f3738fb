"""Inputs of the application: gains, battery and sensor-noise JSON files, and a flight's
settings as plain JSON (a worst case's ``flight`` entry) and back. Every error names the
file and the field."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from quadjax._base.files import write_json
from quadjax._base.validation import ValidationError, check_keys, fail
from quadjax.loop.checks import gains_from_mapping, gains_to_dict, realism_from_dict
from quadjax.loop.scenarios import REFERENCES, get_scenario
from quadjax.models import battery_presets, reference, vehicles
from quadjax.models.battery import check_battery
from quadjax.models.controllers import Controller, get_controller
from quadjax.params import BatteryParams, PhysParams, Realism


def read_json(path, what: str):
    """A JSON file's content; errors name ``what`` and the file, never a CLI flag."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValidationError(f"{what} file {path}: cannot read ({e.strerror})") from None
    try:
        return json.loads(text)  # NaN / Infinity parse, then the checks name their key
    except json.JSONDecodeError as e:
        raise ValidationError(
            f"{what} file {path}: not valid JSON ({e.msg}, line {e.lineno})"
        ) from None


#: The key of a gains file that holds where the gains came from (``quadjax tune`` writes it);
#: it is kept apart from the gain arrays and never read as a gain.
PROVENANCE = "provenance"


def load_gains(path, controller: str | Controller = "afbc", base=None):
    """Read a gains JSON file (the format :func:`save_gains` writes): any subset of
    ``controller``'s gain names, each an array; the rest from ``base`` (its defaults). A
    :data:`PROVENANCE` entry is ignored."""
    ctrl = get_controller(controller) if isinstance(controller, str) else controller
    d = read_json(path, "gains")
    if not isinstance(d, dict):
        fail(f"gains file {path}", type(d).__name__, "a JSON object of gain arrays")
    d = {k: v for k, v in d.items() if k != PROVENANCE}
    return gains_from_mapping(d, ctrl, base, source=f"gains file {path}")


def load_sensor_noise(path):
    """Sensor noise (a :class:`~quadjax.params.Realism`) from a JSON object: any subset of
    phi, theta, psi [rad], z, x, y [m] and period [s] (:func:`quadjax.loop.checks.realism_from_dict`)."""
    return realism_from_dict(read_json(path, "sensor noise"), source=f"sensor noise file {path}")


def battery_from_dict(d: dict, source: str = "battery") -> BatteryParams:
    """A cell's datasheet and pack layout from a mapping with exactly the keys of
    :data:`quadjax.models.battery_presets.DATASHEET_FIELDS` (volts, amp-hours, ohms, amps per cell)."""
    fields = battery_presets.DATASHEET_FIELDS
    check_keys(d, source, fields, required=fields)
    values = {}
    for key in fields:
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValidationError(f"{source}: {key} = {v!r}: expected a number")
        values[key] = float(v)
    bp = BatteryParams(**values)
    check_battery(bp, source=source)
    return bp


def load_battery(path) -> BatteryParams:
    """Read a battery datasheet JSON file (see :func:`battery_from_dict`)."""
    return battery_from_dict(read_json(path, "battery"), source=f"battery file {path}")


def battery_preset_or_file(name_or_path) -> BatteryParams:
    """A preset of :data:`quadjax.models.battery_presets.PRESETS` by name, or a datasheet JSON file."""
    if name_or_path in battery_presets.PRESETS:
        return battery_presets.PRESETS[name_or_path]
    if not str(name_or_path).endswith(".json") and not Path(name_or_path).exists():
        raise ValidationError(
            f"battery = {name_or_path!r} is invalid: expected a preset "
            f"({', '.join(battery_presets.PRESETS)}) or a JSON file",
            "battery",
        )
    return load_battery(name_or_path)


def vehicle_preset_or_file(name_or_path) -> PhysParams:
    """A vehicle preset of :data:`quadjax.models.vehicles.PRESETS` by name, or a vehicle JSON
    file (:func:`quadjax.models.vehicles.vehicle_from_dict`: every error names the file and
    the field)."""
    if name_or_path in vehicles.PRESETS:
        return vehicles.PRESETS[name_or_path]
    if not str(name_or_path).endswith(".json") and not Path(name_or_path).exists():
        raise ValidationError(f"vehicle = {name_or_path!r} is invalid: expected a preset "
                              f"({', '.join(vehicles.PRESETS)}) or a JSON file", "vehicle")  # fmt: skip
    d = read_json(name_or_path, "vehicle")
    return vehicles.vehicle_from_dict(d, source=f"vehicle file {name_or_path}")


#: The columns of a waypoint CSV (psi optional).
WAYPOINT_COLUMNS = ("t", "x", "y", "z", "psi")


def load_waypoints(path) -> reference.WaypointParams:
    """A waypoint CSV (header ``t,x,y,z[,psi]``: seconds, metres, radians; at least two rows,
    times increasing) as the clamped spline through it
    (:func:`quadjax.models.reference.waypoint_params`). Every error names the file and the
    row (the header is row 1)."""
    where = f"waypoint file {path}"
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise ValidationError(f"{where}: cannot read ({getattr(e, 'strerror', None) or e})",
                              "reference") from None  # fmt: skip
    rows = [r for r in rows if any(c.strip() for c in r)]
    header = [c.strip() for c in rows[0]] if rows else []
    if header[:4] != list(WAYPOINT_COLUMNS[:4]) or header[4:] not in ([], ["psi"]):
        raise ValidationError(f"{where}: row 1 is {','.join(header) or 'empty'}: expected the "
                              "header t,x,y,z or t,x,y,z,psi", "reference")  # fmt: skip
    values = []
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise ValidationError(f"{where}: row {i} has {len(r)} values: expected "
                                  f"{len(header)} ({','.join(header)})", "reference")  # fmt: skip
        try:
            v = [float(c) for c in r]
        except ValueError:
            raise ValidationError(f"{where}: row {i} ({','.join(r)}): expected numbers",
                                  "reference") from None  # fmt: skip
        if not all(np.isfinite(v)):
            raise ValidationError(f"{where}: row {i} ({','.join(r)}): expected finite numbers",
                                  "reference")  # fmt: skip
        if values and not v[0] > values[-1][0]:
            raise ValidationError(f"{where}: row {i}: t = {v[0]:g} s after t = "
                                  f"{values[-1][0]:g} s: expected times increasing",
                                  "reference")  # fmt: skip
        if abs(v[0]) > 1e6 or any(abs(x) > 1e4 for x in v[1:]):
            raise ValidationError(f"{where}: row {i}: expected |t| <= 1e6 s and positions "
                                  "within 10 km", "reference")  # fmt: skip
        values.append(v)
    if len(values) < 2:
        raise ValidationError(f"{where}: {len(values)} waypoint(s): expected at least 2 rows "
                              "after the header", "reference")  # fmt: skip
    a = np.asarray(values, np.float64)
    return reference.waypoint_params(a[:, 0], a[:, 1:])


def reference_of(text):
    """``--reference``: a name of :data:`quadjax.loop.scenarios.REFERENCES` or a waypoint CSV."""
    if text is None or text in REFERENCES:
        return text
    if not str(text).endswith(".csv") and not Path(text).exists():
        raise ValidationError(f"reference = {text!r} is invalid: expected one of "
                              f"{', '.join(REFERENCES)} or a waypoint CSV (t,x,y,z[,psi])",
                              "reference")  # fmt: skip
    return load_waypoints(text)


def save_gains(path, gains, provenance: dict | None = None):
    """A gains file: every gain as an array, and where they came from under
    :data:`PROVENANCE` if given."""
    d = gains_to_dict(gains)
    if provenance is not None:
        d[PROVENANCE] = provenance
    write_json(path, d)


def flight_settings(sc) -> dict:
    """Everything that sets one flight of ``sc`` apart from its paper scenario, as plain
    JSON (a worst case's ``flight`` entry): :func:`quadjax.app.api.from_settings` builds it back."""
    cfg, p = sc.config, sc.params
    return {
        "scenario": sc.number, "duration": cfg.duration, "dt": cfg.dt,
        "controller": cfg.controller, "observer_xy": cfg.observer_xy.value,
        "gains": gains_to_dict(p.gains),
        "battery": {f: float(getattr(p.battery, f)) for f in battery_presets.DATASHEET_FIELDS},
        "battery_extraction": getattr(cfg.battery_extraction, "value", cfg.battery_extraction),
        "voltage_sag": cfg.voltage_sag, "sensor_noise": cfg.sensor_noise,
        "rotor_lag": cfg.rotor_lag,
        "realism": {k: np.asarray(v, np.float64).tolist() for k, v in p.realism._asdict().items()},
        "plant": vehicles.vehicle_to_dict(p.plant), "vehicle": vehicles.vehicle_to_dict(p.nominal),
        "reference": {"fn": getattr(sc.ref_fn, "__name__", "?"),
                      "params": {k: np.asarray(v, np.float64).tolist()
                                 for k, v in getattr(p.reference, "_asdict", dict)().items()}},
    }  # fmt: skip


#: The reference functions a flight's settings may name (a user's own function of time
#: cannot be written to a file).
REFERENCE_FNS = {
    "circle": (reference.circle, reference.CircleParams),
    "spiral": (reference.spiral, reference.SpiralParams),
    "hover": (reference.hover, reference.HoverParams),
    "waypoints": (reference.waypoints, reference.WaypointParams),
}


def _settings_reference(d: dict, source: str):
    fn, params = d["fn"], d["params"]
    if fn not in REFERENCE_FNS:
        raise ValidationError(f"{source}: reference.fn = {fn!r}: expected one of "
                              f"{', '.join(REFERENCE_FNS)} (a function of the user's own "
                              "cannot be replayed from a file)")  # fmt: skip
    f, kind = REFERENCE_FNS[fn]
    return f, kind(**{k: np.asarray(v, np.float64) for k, v in params.items()})


def build_kwargs_from_settings(d: dict, source: str = "flight settings") -> tuple:
    """``(scenario number, api.build keywords)`` of :func:`flight_settings`' output, the
    battery and realism checked like any input (``quadjax.app.api.from_settings`` builds it)."""
    try:
        base = get_scenario(d["scenario"]).params
        realism = Realism(**{k: np.asarray(v, np.float64) for k, v in d["realism"].items()})
        params = base._replace(battery=battery_from_dict(d["battery"], source), realism=realism)
        if "vehicle" in d:  # settings without a vehicle fly the paper's
            params = params._replace(
                nominal=vehicles.vehicle_from_dict(d["vehicle"], f"{source}: vehicle"),
                plant=PhysParams(**{k: float(v) for k, v in d["plant"].items()}),
            )
        ref = _settings_reference(d["reference"], source) if "reference" in d else None
        return d["scenario"], dict(reference=ref,
            duration=d["duration"], dt=d["dt"], gains=d["gains"], params=params,
            controller=d["controller"], observer_xy=d["observer_xy"],
            battery_extraction=d["battery_extraction"], voltage_sag=d["voltage_sag"],
            sensor_noise=d["sensor_noise"], rotor_lag=d["rotor_lag"],
        )  # fmt: skip
    except (KeyError, TypeError) as e:
        raise ValidationError(f"{source}: missing or malformed entry {e}") from None
