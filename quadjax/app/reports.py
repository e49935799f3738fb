"""Each command's report writer (metrics.csv, summary.json, figures, gains files, worst
cases, ...) and :func:`load_sweep`, which reads a sweep's folder back. Every file is written
atomically (:mod:`quadjax._base.files`)."""

from __future__ import annotations

import dataclasses
import zipfile
from importlib.metadata import version
from pathlib import Path

import jax
import numpy as np

from quadjax._base import files
from quadjax._base.files import save_figure, write_csv, write_json, write_npz, write_npz_rows
from quadjax._base.numerics import finite_or_none
from quadjax._base.validation import ValidationError
from quadjax.analysis import sampling
from quadjax.app.inputs import flight_settings, read_json, save_gains
from quadjax.loop import metrics
from quadjax.loop.disturbance import from_arrays
from quadjax.models.battery_presets import DATASHEET_FIELDS


def save_figures(figs: dict, out_dir):
    """Save ``{stem: figure}`` as ``out_dir/<stem>.png`` (atomically) and close them."""
    import matplotlib.pyplot as plt  # deferred: matplotlib loads only when figures are written

    for name, fig in figs.items():
        save_figure(fig, Path(out_dir) / f"{name}.png")
        plt.close(fig)


#: Flights above which a sweep's metrics.csv is written only when asked (``--csv yes``):
#: 100,000 rows are about 30 MB of text and 5 s of formatting; table.npz holds every row
#: (docs/performance.md#segments).
CSV_MAX_ROWS = 100_000


def writes_csv(rows: int, csv: str = "auto") -> bool:
    """Whether a sweep of ``rows`` flights writes metrics.csv: ``csv`` is "yes", "no", or
    "auto" (up to :data:`CSV_MAX_ROWS`)."""
    return csv == "yes" or (csv == "auto" and rows <= CSV_MAX_ROWS)


def write_sweep(out: Path, result, csv: str = "auto"):
    """A sweep's summary.json, table.npz (the exact table, and its column names),
    envelope.npz, figures and, as :func:`writes_csv` says, metrics.csv; each written
    atomically, and each from the table's blocks of rows (``result.blocks()``: the held
    table, or a sweep's segment files one at a time), so nothing is held whole."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written

    columns = result.columns
    if writes_csv(len(result), csv):
        _write_metrics_csv(out / "metrics.csv", result)
    write_json(out / "summary.json", result.summary)
    write_npz_rows(out / "table.npz", "table", (len(result), len(columns)), result.blocks(),
                   columns=np.asarray(columns))  # for load_sweep  # fmt: skip
    if result.envelope is not None:
        write_npz(out / "envelope.npz", **result.envelope)
    endurance = result.summary["metrics"].get("endurance_min")
    save_figures(plotting.sweep_figures(result.blocks, columns, result.envelope, endurance), out)


def _write_metrics_csv(path: Path, result, block: int = 65_536):
    """metrics.csv as reported (a diverged flight's tracking errors are nan; table.npz keeps
    the values the analyses read, a diverged flight at the errors it flew)."""
    columns = result.columns
    ints = {"index", "seed", *(m.name for m in metrics.TABLE if m.kind is bool)}
    n_draw = len(columns) - len(metrics.NAMES)  # the draw columns come first, then the metrics
    header = [*columns[:n_draw], *metrics.LABELS, *columns[n_draw:]]
    is_int = [c in ints for c in columns]

    def rows():
        for table in result.blocks():
            for lo in range(0, len(table), block):
                part = table[lo : lo + block]
                shown = metrics.as_reported(metrics.Metrics(*part[:, n_draw:].T))
                cols = [part[:, i].tolist() for i in range(n_draw)]
                cols += [np.asarray(getattr(shown, n)).tolist() for n in metrics.NAMES]
                for r in zip(*cols, strict=True):
                    vals = [int(x) if i else f"{x:.9g}" for i, x in zip(is_int, r, strict=True)]
                    yield [*vals[:n_draw], result.controller, *vals[n_draw:]]

    write_csv(path, header, rows())


def load_sweep(folder):
    """The :class:`~quadjax.analysis.sweep.SweepResult` of a sweep's output folder (``quadjax
    sweep --out DIR``): its exact table (table.npz; metrics.csv where that is missing),
    summary and envelope."""
    from quadjax.analysis.sweep import COLUMNS, SweepResult, SweepSpec

    folder = Path(folder)
    if not folder.is_dir():
        raise ValidationError(f"folder = {str(folder)!r}: not a folder (expected a sweep's "
                              "--out)", "folder")  # fmt: skip
    summary = read_json(folder / "summary.json", "sweep summary")
    try:
        if (folder / "table.npz").exists():
            with np.load(folder / "table.npz") as z:
                table = np.asarray(z["table"], np.float64)
        else:
            import csv

            with open(folder / "metrics.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            table = np.asarray([[float(r[c]) for c in COLUMNS] for r in rows], np.float64)
        cfg = summary["config"]
        spec = SweepSpec(cfg["count"], cfg["inertia_spread"], cfg["mass_spread"],
                         cfg["base_seed"], cfg.get("envelope", 0))  # fmt: skip
        controller = cfg["controller"]
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as e:
        raise ValidationError(f"sweep folder {folder}: not a sweep's output ({e})",
                              "folder") from None  # fmt: skip
    _check_rows(folder, table, spec.count)
    envelope = None
    if (folder / "envelope.npz").exists():
        with np.load(folder / "envelope.npz") as z:
            envelope = {k: z[k] for k in z.files}
    return SweepResult(table, summary, spec, controller, envelope)


def _check_rows(folder: Path, table: np.ndarray, count: int):
    """The table holds one row of every column per flight of the run (run.json's count where
    the folder has one), and so does metrics.csv: a folder that lost rows is refused."""
    from quadjax.analysis.sweep import COLUMNS

    run = folder / files.MANIFEST
    if run.is_file():
        rec = read_json(run, "sweep record")
        spec = rec.get("fields", {}).get("spec", {}) if isinstance(rec, dict) else None
        if not isinstance(spec, dict) or not isinstance(spec.get("count"), int):
            raise ValidationError(f"sweep folder {folder}: its {files.MANIFEST} names no flight "
                                  "count; not a sweep's record", "folder")  # fmt: skip
        count = spec["count"]
    where = f"sweep folder {folder}"
    if table.ndim != 2 or table.shape != (count, len(COLUMNS)):
        raise ValidationError(f"{where}: its table holds {table.shape[0] if table.ndim else 0} "
                              f"rows of {table.shape[-1] if table.ndim else 0} columns, where "
                              f"the run flew {count} flights of {len(COLUMNS)} columns; the "
                              "folder is incomplete (run the sweep again)", "folder")  # fmt: skip
    csv_path = folder / "metrics.csv"
    if csv_path.is_file():
        with open(csv_path, "rb") as f:
            lines = sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))
        if lines != count + 1:
            raise ValidationError(f"{where}: metrics.csv holds {max(lines - 1, 0)} rows, where "
                                  f"the run flew {count} flights; the file is incomplete "
                                  "(table.npz holds every row)", "folder")  # fmt: skip


def tune_spec_dict(spec) -> dict:
    """A :class:`~quadjax.tune.TuneSpec` as plain JSON."""
    return {k: (v._asdict() if hasattr(v, "_asdict") else v)
            for k, v in dataclasses.asdict(spec).items()}  # fmt: skip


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
        "validation_score_best": result.best_score, "best_step": result.best_step,
        "order": result.order,
        "quadjax_version": version("quadjax"), "jax_version": jax.__version__,
    }  # fmt: skip


def write_tune(out: Path, result, spec, sc, command: str | None = None):
    """A tuning run's gains.json (with its provenance), history.csv, summary.json and
    loss.png."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written

    provenance = tune_provenance(result, spec, sc, command)
    save_gains(out / "gains.json", result.gains, provenance)
    header = list(result.history[0].keys())
    fmt = lambda v: "" if v is None else (f"{v:.9g}" if isinstance(v, float) else v)  # noqa: E731
    write_csv(out / "history.csv", header, [[fmt(r[h]) for h in header] for r in result.history])
    write_json(out / "summary.json", {
        **provenance, "observer_xy": sc.config.observer_xy.value,
        "spec": tune_spec_dict(spec),
        "validation_paper_gains": result.history[0]["val_loss"],
        "validation_best": provenance["validation_score_best"],
        "compile_s": result.compile_s, "step_s": result.step_s, "wall_s": result.wall_s,
        "quick_compile": result.quick_compile, "traced_s": result.traced_s,
        "train_flights": result.flights, "val_flights": result.val_flights,
    })  # fmt: skip
    save_figures({"loss": plotting.loss_figure(result.history)}, out)


def write_compare(out: Path, result):
    """A comparison's compare.csv (one row per controller, gains and scenario),
    summary.json and figures."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written

    fields = result.fields
    fmt = lambda v: f"{v:.6g}" if isinstance(v, float) else v  # noqa: E731
    write_csv(out / "compare.csv", fields, [[fmt(r[f]) for f in fields] for r in result.rows])
    write_json(out / "summary.json", {"spec": dataclasses.asdict(result.spec), "rows": result.rows})
    save_figures(plotting.compare_figures(result), out)


def write_worst_case(out: Path, found, spec, flight, baselines: list, command: str | None = None):
    """A worst case's worst.npz (the disturbance), worst.json (margin, flags, budget, the
    flight's settings, the baselines), comparison.csv, the figures of ``flight`` (the worst
    case flown again with recording) and search.png."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written
    from quadjax.loop.metrics import MARGINS

    d = found.disturbance
    write_npz(out / "worst.npz", **{k: v for k, v in d._asdict().items() if v is not None})
    unit = MARGINS[spec.margin].unit
    summary = {
        "margin": found.margin, "margin_name": found.margin_name, "unit": unit,
        "diverged": found.diverged, "flights": found.flights, "wall_s": found.wall_s,
        "compile_s": found.compile_s, "beta": spec.beta, "around": spec.around,
        "radius": spec.radius if spec.around == "draws" else None, "norm": found.norm,
        "push": found.push, "factors": np.asarray(d.factors, np.float64).tolist(),
        "spec": dataclasses.asdict(spec), "flight": flight_settings(flight.scenario),
        "metrics": found.metrics, "random": baselines, "history": found.history,
        "explore_worst": found.explore_worst, "command": command,
        "quadjax_version": version("quadjax"), "jax_version": jax.__version__,
    }  # fmt: skip
    write_json(out / "worst.json", summary)
    rows = [["search", found.flights, f"{found.wall_s:.3f}", f"{found.margin:.6g}",
             int(found.diverged)]]  # fmt: skip
    rows += [[f"random x{b['multiple']:g}", b["flights"], f"{b['wall_s']:.3f}", f"{b['worst']:.6g}",
              b["diverged"]] for b in baselines]  # fmt: skip
    write_csv(out / "comparison.csv",
              ["method", "flights", "wall_s", f"worst_{spec.margin}", "diverged"], rows)  # fmt: skip
    sc = flight.scenario
    figs = plotting.flight_figures(flight.arrays(), sc.number, sc.config.wind)
    figs["search"] = plotting.worst_case_figure(found.history, baselines, spec.margin, unit)
    save_figures(figs, out)


def write_sensitivity(out: Path, result, sc, command: str | None = None):
    """A sensitivity's sensitivity.csv (ranked), summary.json and tornado.png."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written

    write_csv(out / "sensitivity.csv", ["rank", "parameter", "value", "elasticity_mean",
                                        "elasticity_std"],
              [[i + 1, r["parameter"], f"{r['value']:.6g}", f"{r['mean']:.6g}", f"{r['std']:.6g}"]
               for i, r in enumerate(result["rows"])])  # fmt: skip
    write_json(out / "summary.json", {
        "metric": result["metric"], "unit": result["unit"], "flights": result["flights"],
        "used": result["used"], "spec": dataclasses.asdict(result["spec"]),
        "flight": flight_settings(sc), "wall_s": result["wall_s"], "command": command,
        "metric_mean": finite_or_none(float(np.mean(result["values"]))),
        "rows": [{**r, "mean": finite_or_none(r["mean"]), "std": finite_or_none(r["std"])} for r in result["rows"]],
        "quadjax_version": version("quadjax"), "jax_version": jax.__version__,
    })  # fmt: skip
    save_figures({"tornado": plotting.tornado_figure(result)}, out)


def _event_margin(event: str, g) -> dict:
    """The worst-case margin (:data:`quadjax.analysis.falsification.MARGINS`) an event's limit state
    ``g`` reads: its name and value (None where the flight diverged)."""
    from quadjax.analysis.reliability import parse_event

    kind, x = parse_event(event)
    name, offset = {"tilt": ("max_tilt", x), "error": ("max_pos_err", x)}.get(
        kind, ("divergence", 1.0))  # fmt: skip
    value = finite_or_none(g)
    return {"margin_name": name, "margin": None if value is None else value + offset}


def load_sensitivity(folder):
    """The :class:`~quadjax.analysis.elasticities.Sensitivity` of ``quadjax sensitivity
    --out DIR`` (its summary.json; the per-flight elasticities are not kept, so
    ``per_flight`` is empty and ``values`` holds the metric's mean)."""
    from quadjax.analysis.elasticities import Sensitivity, SensitivitySpec

    s = _summary(folder, "sensitivity")
    try:
        nan = float("nan")
        rows = [{**r, "mean": nan if r["mean"] is None else r["mean"],
                 "std": nan if r["std"] is None else r["std"]} for r in s["rows"]]  # fmt: skip
        mean = nan if s["metric_mean"] is None else s["metric_mean"]
        return Sensitivity(s["metric"], s["unit"], rows, {}, np.asarray([mean]), s["flights"],
                           s["used"], s["wall_s"], SensitivitySpec(**s["spec"]))  # fmt: skip
    except (KeyError, TypeError, ValueError) as e:
        raise ValidationError(f"sensitivity folder {folder}: not a sensitivity's output ({e})",
                              "folder") from None  # fmt: skip


def load_failure_probability(folder):
    """The :class:`~quadjax.analysis.reliability.FailureProbability` of ``quadjax
    failure-prob --out DIR`` (its summary.json, and worst.npz where it has one)."""
    from quadjax.analysis.reliability import FailureProbability

    folder = Path(folder)
    s = _summary(folder, "failure-probability")
    worst = None
    if (folder / "worst.npz").exists():
        with np.load(folder / "worst.npz") as z:
            worst = from_arrays({n: z[n] for n in z.files})
    try:
        return FailureProbability.of({**s, "levels": tuple(s.get("levels", ())), "worst": worst})
    except TypeError as e:
        raise ValidationError(f"failure-probability folder {folder}: not a failure-prob's "
                              f"output ({e})", "folder") from None  # fmt: skip


def load_worst_case(folder):
    """The :class:`~quadjax.analysis.falsification.WorstCase` of ``quadjax worst-case --out
    DIR`` (worst.json and worst.npz)."""
    from quadjax.analysis.falsification import WorstCase

    folder = Path(folder)
    s = read_json(folder / "worst.json", "worst case")
    try:
        with np.load(folder / "worst.npz") as z:
            d = from_arrays({n: z[n] for n in z.files})
        return WorstCase(d, s["margin"], s["margin_name"], s["diverged"], s["metrics"],
                         s["flights"], s["wall_s"], s["compile_s"], s["history"],
                         s["explore_worst"], s["norm"], s.get("push", s["norm"]))  # fmt: skip
    except (OSError, KeyError, ValueError) as e:
        raise ValidationError(f"worst-case folder {folder}: not a worst case's output ({e})",
                              "folder") from None  # fmt: skip


def _summary(folder, what: str) -> dict:
    return read_json(Path(folder) / "summary.json", f"{what} summary")


def write_failure_prob(out: Path, result, sc, command: str | None = None):
    """A failure-probability estimate's summary.json (p, ci_low, ci_high, flights, method,
    and what it rests on), estimate.png (the estimate against flights simulated) and, for
    auto and subset, worst.npz and worst.json (the flight of the largest margin seen:
    ``quadjax simulate --replay`` flies it)."""
    from quadjax.analysis.reliability import running
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written

    arrays = ("trace", "design_point", "worst")  # written apart, or not at all
    keep = {k: v for k, v in result.to_dict().items()
            if k not in arrays and (v is not None or k in ("p", "ci_low", "ci_high"))}  # fmt: skip
    keep["levels"] = [dict(lv) for lv in keep.get("levels") or ()]
    if "worst_g" in keep:
        keep["worst_g"] = finite_or_none(keep["worst_g"])
    worst = result.get("worst")
    if worst is not None:  # the largest margin seen: a flight `simulate --replay` flies
        write_npz(out / "worst.npz", **{k: v for k, v in worst._asdict().items() if v is not None})
        write_json(out / "worst.json", {
            **_event_margin(result["event"], result.get("worst_g")), "event": result["event"],
            "diverged": not np.isfinite(result["worst_g"]),
            "source": f"failure-prob ({result['method']}): the largest margin seen",
            "factors": np.asarray(worst.factors, np.float64).tolist(),
            "flight": flight_settings(sc), "command": command,
        })  # fmt: skip
    dp = result.get("design_point")
    if dp is not None:
        keep["design_point"] = {"beta": dp["beta"], "g": dp["g"], "flights": dp["flights"]}
        write_npz(out / "design_point.npz", z=dp["z"])
    write_json(out / "summary.json", {
        **keep, "flight": flight_settings(sc), "command": command,
        "quadjax_version": version("quadjax"), "jax_version": jax.__version__,
    })  # fmt: skip
    fig = plotting.estimate_figure({result["method"]: running(result)}, result["event"])
    save_figures({"estimate": fig}, out)


def write_battery(out: Path, r: dict, bp, settings: dict, title: str):
    """A stand-alone discharge's discharge.csv, summary.json and discharge.png (``quadjax
    battery --out``); ``r`` is :func:`quadjax.models.discharge.discharge_to_cutoff`'s result."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when figures are written

    rows = [[f"{x:.6f}" for x in row] for row in
            zip(r["t"], r["voltage"], r["soc"], r["current"], strict=True)]  # fmt: skip
    write_csv(out / "discharge.csv", ["t", "voltage", "soc", "current"], rows)
    save_figures({"discharge": plotting.discharge_figure(r, title)}, out)
    datasheet = {f: float(getattr(bp, f)) for f in DATASHEET_FIELDS}
    write_json(out / "summary.json", {
        "battery": settings["battery"], "datasheet": datasheet, **{k: v for k, v in
        settings.items() if k != "battery"}, "time_to_cutoff_s": r["time_to_cutoff_s"],
        "reached_cutoff": r["reached_cutoff"], "energy_wh": r["energy_wh"], "model": r["model"],
    })  # fmt: skip
