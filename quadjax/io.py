"""Files: atomic writes, output folders that never silently overwrite, gains and battery JSON.

Every result file is written to a temporary file in the same folder and renamed into
place (``os.replace`` is atomic on POSIX), so an interrupted run never leaves a
half-written npz, csv, json or png.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from quadjax import battery
from quadjax.params import GAIN_NAMES, BatteryParams, Gains
from quadjax.validation import ValidationError, check_battery

RESULT_SUFFIXES = (".npz", ".csv", ".json", ".png")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes(path, data: bytes):
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text: str):
    write_bytes(path, text.encode())


def write_json(path, obj):
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def write_npz(path, **arrays):
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    write_bytes(path, buf.getvalue())


def write_csv(path, header, rows):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_text(path, buf.getvalue())


def save_figure(fig, path, dpi=110):
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")


def holds_results(folder) -> bool:
    folder = Path(folder)
    return folder.is_dir() and any(
        p.suffix in RESULT_SUFFIXES for p in folder.iterdir() if p.is_file()
    )


def prepare_out(out, default: str, force: bool) -> Path:
    """The output folder. An explicit ``out`` holding results needs ``force``; the default
    name never collides (``runs/scenario1``, then ``runs/scenario1-2``, ...)."""
    if out is None:
        base = Path(default)
        cand, i = base, 1
        while holds_results(cand):
            i += 1
            cand = base.with_name(f"{base.name}-{i}")
        cand.mkdir(parents=True, exist_ok=True)
        return cand
    out = Path(out)
    if holds_results(out) and not force:
        raise ValidationError(
            f"--out {out} already holds results: expected an empty or new folder "
            "(pass --force to overwrite)"
        )
    if out.exists() and not out.is_dir():
        raise ValidationError(f"--out {out} is a file: expected a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValidationError(f"--out {out}: cannot create the folder ({e.strerror})") from None
    return out


def gains_from_dict(d: dict, base: Gains | None = None, source: str = "gains") -> Gains:
    """Gains with the entries of ``d`` (any subset of the gain names, arrays of 6) replaced."""
    from quadjax.validation import check_gains

    base = Gains() if base is None else base
    if not isinstance(d, dict):
        raise ValidationError(
            f"{source}: expected a JSON object of gain arrays, got {type(d).__name__}"
        )
    unknown = sorted(set(d) - set(GAIN_NAMES))
    if unknown:
        raise ValidationError(
            f"{source}: unknown key {unknown[0]!r}: expected any of {', '.join(GAIN_NAMES)}"
        )
    changes = {}
    for key, value in d.items():
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValidationError(
                f"{source}: {key} = {value!r}: expected a list of 6 numbers"
            ) from None
        if arr.shape != (6,):
            raise ValidationError(
                f"{source}: {key} has shape {arr.shape}: expected a list of 6 numbers "
                "(phi, theta, psi, z, x, y)"
            )
        changes[key] = arr
    gains = base._replace(**changes)
    check_gains(gains, source)
    return gains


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


def load_gains(path, base: Gains | None = None) -> Gains:
    """Read a gains JSON file (the format :func:`save_gains` writes)."""
    return gains_from_dict(read_json(path, "gains"), base, source=f"gains file {path}")


def battery_from_dict(d: dict, source: str = "battery") -> BatteryParams:
    """A cell's datasheet and pack layout from a mapping with exactly the keys of
    :data:`quadjax.battery.DATASHEET_FIELDS` (volts, amp-hours, ohms, amps per cell)."""
    if not isinstance(d, dict):
        raise ValidationError(f"{source}: expected a JSON object, got {type(d).__name__}")
    fields = battery.DATASHEET_FIELDS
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
    """A preset of :data:`quadjax.battery.PRESETS` by name, or a datasheet JSON file."""
    if name_or_path in battery.PRESETS:
        return battery.PRESETS[name_or_path]
    if not str(name_or_path).endswith(".json") and not Path(name_or_path).exists():
        raise ValidationError(
            f"battery = {name_or_path!r} is invalid: expected a preset "
            f"({', '.join(battery.PRESETS)}) or a JSON file"
        )
    return load_battery(name_or_path)


def gains_to_dict(gains: Gains, names=GAIN_NAMES) -> dict:
    out = {}
    for n in names:
        vals = [float(v) for v in np.asarray(getattr(gains, n), dtype=float)]
        if not all(math.isfinite(v) for v in vals):
            raise ValidationError(f"gains.{n} = {vals}: expected finite numbers")
        out[n] = vals
    return out


def save_gains(path, gains: Gains, names=GAIN_NAMES):
    write_json(path, gains_to_dict(gains, names))
