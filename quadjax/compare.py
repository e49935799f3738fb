"""A fair comparison of controllers: every controller on the same draws.

Each controller flies (a) the same ``count`` gust seeds x inertia draws of scenario 2
(:class:`~quadjax.sweep.SweepSpec`, draws from (seed, index) alone, so every controller
meets exactly the same gusts and the same inertia errors) and (b) scenario 3 (the spiral
with the plant's inertia 40 % off the nominal model), each with the gains given for it
(its defaults, or gains tuned by ``quadjax tune`` with the same budget). Every row counts
every flight; a diverged flight counts at the errors it flew until it diverged.
"""

from __future__ import annotations

import jax
import numpy as np

from quadjax import api
from quadjax.controllers import get_controller
from quadjax.sweep import COLUMNS, SweepSpec, metrics_table, position_rms, run_sweep
from quadjax.validation import fail

ROW_FIELDS = (
    "controller", "gains", "scenario", "flights", "diverged", "pos_rms_p50", "pos_rms_p95",
    "pos_rms_max", "max_pos_err_p50", "max_pos_err_p95", "max_pos_err_max", "max_tilt_deg",
    "energy_j_mean",
)  # fmt: skip


def _row(controller, gains_label, scenario, table) -> dict:
    col = {c: i for i, c in enumerate(COLUMNS)}
    pos = position_rms(table)
    mpe = table[:, col["max_pos_err"]]
    tilt = np.maximum(table[:, col["max_roll_deg"]], table[:, col["max_pitch_deg"]])
    p = lambda v, q: float(np.percentile(v, q))  # noqa: E731
    return {
        "controller": controller, "gains": gains_label, "scenario": scenario,
        "flights": int(len(table)), "diverged": int((table[:, col["diverged"]] > 0.5).sum()),
        "pos_rms_p50": p(pos, 50), "pos_rms_p95": p(pos, 95), "pos_rms_max": float(pos.max()),
        "max_pos_err_p50": p(mpe, 50), "max_pos_err_p95": p(mpe, 95),
        "max_pos_err_max": float(mpe.max()), "max_tilt_deg": float(tilt.max()),
        "energy_j_mean": float(table[:, col["energy_j"]].mean()),
    }  # fmt: skip


def compare(
    controllers,
    gains: dict | None = None,
    *,
    count: int = 1000,
    duration: float | None = None,
    inertia_spread: float = 0.4,
    base_seed: int = 4242,
    envelope: int = 64,
    scenario3_duration: float | None = None,
    progress: bool = False,
) -> dict:
    """Run every controller in ``controllers`` with each gains set of ``gains`` (``{label:
    {controller: gains or None}}``; None: its defaults; default ``{"default": {}}``) on
    scenario 2 and scenario 3. Returns ``{"rows": [...]`` (of :data:`ROW_FIELDS`)``, "tables":
    {(c, label): table}, "pos_rms": {(c, label): per-flight position rms}, "envelopes": {(c, label): {"t", "pos_err"}} (empty with envelope=0), ...}``. ``duration``
    and ``scenario3_duration`` default to the scenarios' own (60 s and 40 s)."""
    gains = {"default": {}} if gains is None else gains
    if not controllers:
        fail("controllers", controllers, "at least one controller name")
    for c in controllers:
        get_controller(c)
    spec = SweepSpec(count, inertia_spread, base_seed=base_seed, envelope=envelope)
    rows, tables, envelopes = [], {}, {}
    for label, per_controller in gains.items():
        for c in controllers:
            g = per_controller.get(c)
            sc2 = api.build(2, duration=duration, controller=c, gains=g)
            r = run_sweep(sc2, spec, progress=progress)
            tables[c, label] = r.table
            if envelope:
                envelopes[c, label] = r.envelope
            rows.append(_row(c, label, 2, r.table))
            f3 = api.simulate(3, controller=c, gains=g, record_every=0, duration=scenario3_duration)
            one = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], f3.metrics)
            rows.append(_row(c, label, 3, metrics_table([0], 0, [[1.4, 1.4, 1.4, 1.0]], one)))
    pos_rms = {k: position_rms(t) for k, t in tables.items()}
    return {"rows": rows, "fields": ROW_FIELDS, "tables": tables, "pos_rms": pos_rms,
            "envelopes": envelopes, "spec": spec}  # fmt: skip
