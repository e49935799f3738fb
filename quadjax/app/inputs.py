"""Inputs of the application: gains, battery and sensor-noise JSON files, and a flight's
settings as plain JSON (a worst case's ``flight`` entry) and back. Every error names the
file and the field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from quadjax._base.files import write_json
from quadjax._base.validation import ValidationError, fail
from quadjax.loop.checks import gains_from_mapping, gains_to_dict, realism_from_dict
from quadjax.loop.scenarios import get_scenario
from quadjax.models import battery_presets
from quadjax.models.battery import check_battery
from quadjax.models.controllers import Controller, get_controller
from quadjax.params import BatteryParams, Realism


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
    if not isinstance(d, dict):
        raise ValidationError(f"{source}: expected a JSON object, got {type(d).__name__}")
    fields = battery_presets.DATASHEET_FIELDS
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValidationError(
            f"{source}: unknown key {unknown[0]!r}: expected exactly {', '.join(fields)}"
        )
    missing = [f for f in fields if f not in d]
    if missing:
        raise ValidationError(f"{source}: missing {', '.join(missing)}: expected all of "
                              f"{', '.join(fields)}")  # fmt: skip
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
    }  # fmt: skip


def build_kwargs_from_settings(d: dict, source: str = "flight settings") -> tuple:
    """``(scenario number, api.build keywords)`` of :func:`flight_settings`' output, the
    battery and realism checked like any input (``quadjax.app.api.from_settings`` builds it)."""
    try:
        base = get_scenario(d["scenario"]).params
        realism = Realism(**{k: np.asarray(v, np.float64) for k, v in d["realism"].items()})
        params = base._replace(battery=battery_from_dict(d["battery"], source), realism=realism)
        return d["scenario"], dict(
            duration=d["duration"], dt=d["dt"], gains=d["gains"], params=params,
            controller=d["controller"], observer_xy=d["observer_xy"],
            battery_extraction=d["battery_extraction"], voltage_sag=d["voltage_sag"],
            sensor_noise=d["sensor_noise"], rotor_lag=d["rotor_lag"],
        )  # fmt: skip
    except (KeyError, TypeError) as e:
        raise ValidationError(f"{source}: missing or malformed entry {e}") from None
