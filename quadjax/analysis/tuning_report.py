"""The tuning report: methods and losses at an equal budget, judged on held-out draws.

:func:`held_out` flies a gains set on a held-out sweep (seeds neither training nor
validation draws) and gives the numbers the report compares: the mean position rms, the
worst decile (the mean of the worst 10 % of per-flight position rms), the diverged flights
and the mean energy. :func:`run_report` tunes each :class:`Run` of a list (method, loss,
gains tuned, scenarios, realism), evaluates every result and the paper's gains on the same
held-out flights, and keeps each run's validation curve against the flights it simulated.
:func:`quadjax.app.plotting.tuning_report_figure` draws it; ``benchmarks/tuning_report.py``
runs it at the issue's size and notebook 03 at a small one.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from quadjax.analysis import tuning
from quadjax.analysis.sampling import HELD_OUT_SEED
from quadjax.analysis.sweep import SweepSpec, run_sweep
from quadjax.loop import metrics
from quadjax.loop.closed_loop import flight_metrics
from quadjax.loop.scenarios import build, scenario_at
from quadjax.params import REALISM


@dataclasses.dataclass(frozen=True)
class Run:
    """One tuning run of the report."""

    label: str
    method: str = "adam"
    cvar: float | None = None
    names: tuple | None = None  # default: the controller's tunable gains
    scenarios: tuple = (2,)
    realism: str = "off"  # a level of REALISM, in training


def worst_decile(values) -> float:
    """The mean of the worst (largest) 10 % of ``values`` (at least one)."""
    v = np.sort(np.asarray(values, float))
    k = max(1, int(np.ceil(0.1 * len(v))))
    return float(v[-k:].mean())


def held_out(sc, gains, count: int, inertia_spread: float = 0.4, seed: int = HELD_OUT_SEED):
    """``gains`` on ``count`` held-out flights of ``sc``: a dict of the report's numbers
    and the per-flight position rms (a diverged flight at the rms it flew)."""
    s = sc.replace(params=sc.params._replace(gains=gains))
    r = run_sweep(s, SweepSpec(count, inertia_spread, base_seed=seed))
    pos = r.position_rms
    return {
        "mean": float(pos.mean()), "worst_decile": worst_decile(pos),
        "diverged": int(r.diverged.sum()), "energy_j": float(r.column("energy_j").mean()),
        "pos_rms": pos.tolist(),
    }  # fmt: skip


def across_scenarios(gains, held_out_flights: int = 256) -> dict:
    """What tuning on one scenario costs on the others: ``gains`` on scenario 1 (the circle,
    60 s, one flight), scenario 2 (``held_out_flights`` held-out gusts x inertia draws,
    60 s, their mean and worst decile) and scenario 3 (the spiral with +40 % inertia, 40 s,
    one flight): position rms [m], max tilt [deg], energy [J], diverged."""
    out = {}
    for number in (1, 3):
        sc = build(number, gains=gains)
        m = flight_metrics(sc)  # a diverged flight at the errors it flew
        out[f"scenario{number}"] = {
            "pos_rms": float(metrics.pos_rms(m)), "max_tilt_deg": float(metrics.max_tilt(m)),
            "energy_j": float(m.energy_j), "diverged": bool(m.diverged),
        }  # fmt: skip
    sc2 = build(2, gains=gains)
    h = held_out(sc2, sc2.params.gains, held_out_flights)
    out["scenario2"] = {k: h[k] for k in ("mean", "worst_decile", "diverged", "energy_j")}
    return out


def run_report(runs, *, steps=30, batch=16, duration=10.0, val_every=5, val_count=64, val_duration=None,
               held_out_count=1000, across_count=0, seed=0, progress=False) -> dict:  # fmt: skip
    """Tune every run of ``runs`` with the same budget and seeds, then evaluate the paper's
    gains and every tuned set on the same held-out scenario-2 flights, at every level of
    :data:`REALISM`. Returns ``{"settings", "paper", "runs": [...]}``; each run has its
    ``history`` (validation score against flights simulated), ``gains`` and ``held_out``
    (``{level: ...}``); with ``across_count``, also :func:`across_scenarios` (``across``,
    and ``across_paper`` for the paper's gains)."""
    evaluation = {k: scenario_at(2, duration, k) for k in REALISM}
    paper_gains = evaluation["off"].params.gains
    out = {
        "settings": {"steps": steps, "batch": batch, "duration": duration,
                     "val_every": val_every, "val_count": val_count, "val_duration": val_duration,
                     "held_out_count": held_out_count, "held_out_seed": HELD_OUT_SEED,
                     "seed": seed},
        "paper": {k: held_out(sc, paper_gains, held_out_count) for k, sc in evaluation.items()},
        "runs": [],
        "across_paper": across_scenarios(paper_gains, across_count) if across_count else None,
    }  # fmt: skip
    for run in runs:
        scs = [scenario_at(n, duration, run.realism) for n in run.scenarios]
        spec = tuning.TuneSpec(steps, batch, seed, run.names, cvar=run.cvar, val_every=val_every,
                               val_count=val_count, method=run.method, val_duration=val_duration)  # fmt: skip
        t0 = time.perf_counter()
        res = tuning.tune(scs, spec, progress=progress)
        wall = time.perf_counter() - t0
        gains = {n: np.asarray(getattr(res.gains, n)).tolist() for n in res.gains._fields}
        out["runs"].append({
            **dataclasses.asdict(run), "wall_s": wall, "best_step": res.best_step,
            "step_s": res.step_s if np.isfinite(res.step_s) else None, "compile_s": res.compile_s, "order": res.order, "gains": gains,
            "history": [{k: r[k] for k in ("step", "flights", "wall_s", "val_loss", "train_loss")}
                        for r in res.history],
            "held_out": {k: held_out(sc, res.gains, held_out_count)
                         for k, sc in evaluation.items()},
            "across": across_scenarios(res.gains, across_count) if across_count else None,
        })  # fmt: skip
        if progress:
            h = out["runs"][-1]["held_out"]
            print(f"  {run.label}: held-out mean " + ", ".join(
                f"{h[k]['mean']:.4f} m ({k})" for k in REALISM) + f"; {wall:.0f} s")  # fmt: skip
    return out
