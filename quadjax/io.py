"""Files: atomic writes, output folders that never silently overwrite, gains and battery JSON.

Every result file is written to a temporary file in the same folder and renamed into
place (``os.replace`` is atomic on POSIX), so an interrupted run never leaves a
half-written npz, csv, json or png.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import os
import tempfile
from importlib.metadata import version
from pathlib import Path

import jax
import numpy as np

from quadjax import battery, metrics, sampling
from quadjax.battery import check_battery
from quadjax.checks import gains_from_mapping, realism_from_dict
from quadjax.controllers import Controller, get_controller
from quadjax.params import BatteryParams
from quadjax.validation import ValidationError, fail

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


def save_figures(figs: dict, out_dir):
    """Save ``{stem: figure}`` as ``out_dir/<stem>.png`` (atomically) and close them."""
    import matplotlib.pyplot as plt  # deferred: matplotlib loads only when figures are written

    for name, fig in figs.items():
        save_figure(fig, Path(out_dir) / f"{name}.png")
        plt.close(fig)


def holds_results(folder) -> bool:
    folder = Path(folder)
    return folder.is_dir() and any(
        p.suffix in RESULT_SUFFIXES for p in folder.iterdir() if p.is_file()
    )


def _mkdir(path: Path):
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValidationError(
            f"out = {str(path)!r}: cannot create the folder ({e.strerror})", "out"
        ) from None


def prepare_out(out, default: str, force: bool) -> Path:
    """The output folder. An explicit ``out`` holding results needs ``force``; the default
    name never collides (``runs/scenario1``, then ``runs/scenario1-2``, ...)."""
    if out is None:
        base = Path(default)
        cand, i = base, 1
        while holds_results(cand):
            i += 1
            cand = base.with_name(f"{base.name}-{i}")
        _mkdir(cand)
        return cand
    out = Path(out)
    if out.exists() and not out.is_dir():
        fail("out", str(out), "a folder, not a file")
    if holds_results(out) and not force:
        raise ValidationError(
            f"out = {str(out)!r} already holds results: expected an empty or new folder "
            "(or force to overwrite)",
            "out",
        )
    _mkdir(out)
    return out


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
    phi, theta, psi [rad], z, x, y [m] and period [s] (:func:`quadjax.checks.realism_from_dict`)."""
    return realism_from_dict(read_json(path, "sensor noise"), source=f"sensor noise file {path}")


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


def gains_to_dict(gains) -> dict:
    """Every gain of a gains pytree as a list of floats (finite)."""
    out = {}
    for n in gains._fields:
        vals = np.asarray(getattr(gains, n), dtype=float).tolist()
        if not np.all(np.isfinite(vals)):
            fail(f"gains.{n}", vals, "finite numbers")
        out[n] = vals
    return out


def save_gains(path, gains, provenance: dict | None = None):
    """A gains file: every gain as an array, and where they came from under
    :data:`PROVENANCE` if given."""
    d = gains_to_dict(gains)
    if provenance is not None:
        d[PROVENANCE] = provenance
    write_json(path, d)


def write_sweep(out: Path, result: dict):
    """A sweep's metrics.csv, summary.json, envelope.npz and figures, each written
    atomically."""
    from quadjax import plotting  # deferred: matplotlib loads only when figures are written

    table, columns = result["table"], result["columns"]
    ints = {"index", "seed", *(m.name for m in metrics.TABLE if m.kind is bool)}
    n_draw = len(columns) - len(metrics.NAMES)  # the draw columns come first, then the metrics
    header = [*columns[:n_draw], *metrics.LABELS, *columns[n_draw:]]
    rows = []
    for r in table:
        vals = [int(x) if c in ints else f"{x:.9g}" for c, x in zip(columns, r, strict=True)]
        rows.append([*vals[:n_draw], result["controller"], *vals[n_draw:]])
    write_csv(out / "metrics.csv", header, rows)
    write_json(out / "summary.json", result["summary"])
    if "envelope" in result:
        write_npz(out / "envelope.npz", **result["envelope"])
    save_figures(plotting.sweep_figures(table, columns, result.get("envelope")), out)


def tune_provenance(result, spec, sc, command: str | None = None) -> dict:
    """Where tuned gains came from: the command, seeds, method and loss, the versions and
    the validation score (gains.json's :data:`PROVENANCE`)."""
    scores = [r["val_loss"] for r in result.history if r["val_loss"] is not None]
    scenarios = list(result.scenarios) or [sc.number]
    one = lambda xs: xs[0] if len(xs) == 1 else xs  # noqa: E731
    return {
        "command": command, "scenario": one(scenarios),
        "controller": sc.config.controller, "method": result.method,
        "loss": "mean" if spec.cvar is None else f"cvar {spec.cvar:g}",
        "tuned": list(result.names), "steps": len(result.history) - 1, "batch": spec.batch,
        "population": None if result.method == "adam" else spec.population_size,
        "duration": sc.config.duration, "base_seed": spec.base_seed,
        "sensor_noise": sc.config.sensor_noise, "rotor_lag": sc.config.rotor_lag,
        "realism": ({k: np.asarray(v).tolist() for k, v in sc.params.realism._asdict().items()}
                    if sc.config.sensor_noise or sc.config.rotor_lag else None),
        # scenario j of a mixture draws from the streams TRAIN_STREAM + j, VALIDATION_STREAM + j
        "train_seed": one([sampling.stream_seed(spec.base_seed, sampling.TRAIN_STREAM + j)
                           for j in range(len(scenarios))]),
        "validation_seed": one([sampling.stream_seed(spec.base_seed, sampling.VALIDATION_STREAM + j)
                                for j in range(len(scenarios))]),
        "validation_count": spec.val_count, "validation_score_start": scores[0] if scores else None,
        "validation_score_best": min(scores) if scores else None, "best_step": result.best_step,
        "order": result.order,
        "quadjax_version": version("quadjax"), "jax_version": jax.__version__,
    }  # fmt: skip


def write_tune(out: Path, result, spec, sc, command: str | None = None):
    """A tuning run's gains.json (with its provenance), history.csv, summary.json and
    loss.png."""
    from quadjax import plotting  # deferred: matplotlib loads only when figures are written

    provenance = tune_provenance(result, spec, sc, command)
    save_gains(out / "gains.json", result.gains, provenance)
    header = list(result.history[0].keys())
    fmt = lambda v: "" if v is None else (f"{v:.9g}" if isinstance(v, float) else v)  # noqa: E731
    write_csv(out / "history.csv", header, [[fmt(r[h]) for h in header] for r in result.history])
    write_json(out / "summary.json", {
        **provenance, "observer_xy": sc.config.observer_xy.value,
        "spec": {k: (v._asdict() if hasattr(v, "_asdict") else v)
                 for k, v in dataclasses.asdict(spec).items()},
        "validation_paper_gains": result.history[0]["val_loss"],
        "validation_best": provenance["validation_score_best"],
        "compile_s": result.compile_s, "step_s": result.step_s,
    })  # fmt: skip
    save_figures({"loss": plotting.loss_figure(result.history)}, out)


def write_compare(out: Path, result: dict):
    """A comparison's compare.csv (one row per controller, gains and scenario),
    summary.json and figures."""
    from quadjax import plotting  # deferred: matplotlib loads only when figures are written

    fields = result["fields"]
    fmt = lambda v: f"{v:.6g}" if isinstance(v, float) else v  # noqa: E731
    write_csv(out / "compare.csv", fields, [[fmt(r[f]) for f in fields] for r in result["rows"]])
    write_json(
        out / "summary.json", {"spec": dataclasses.asdict(result["spec"]), "rows": result["rows"]}
    )
    save_figures(plotting.compare_figures(result), out)
