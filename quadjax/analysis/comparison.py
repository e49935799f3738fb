"""A fair comparison of controllers: every controller on the same draws.

Each controller flies (a) the same ``count`` gust seeds x inertia draws of scenario 2
(:class:`~quadjax.analysis.sweep.SweepSpec`, draws from (seed, index) alone, so every controller
meets exactly the same gusts and the same inertia errors) and (b) scenario 3 (the spiral
with the plant's inertia 40 % off the nominal model), each with the gains given for it
(its defaults, or gains tuned by ``quadjax tune`` with the same budget). Every row counts
every flight; a diverged flight counts at the errors it flew until it diverged.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from quadjax._base.validation import fail
from quadjax.analysis.sampling import HELD_OUT_SEED
from quadjax.analysis.sweep import SweepResult, SweepSpec, metrics_table, run_sweep
from quadjax.loop.closed_loop import flight_metrics
from quadjax.loop.scenarios import build
from quadjax.models.controllers import get_controller
from quadjax.params import SimConfig

ROW_FIELDS = (
    "controller", "gains", "scenario", "flights", "diverged", "pos_rms_p50", "pos_rms_p95",
    "pos_rms_max", "max_pos_err_p50", "max_pos_err_p95", "max_pos_err_max", "max_tilt_deg",
    "energy_j_mean",
)  # fmt: skip


def _row(controller, gains_label, scenario, r: SweepResult) -> dict:
    pos, mpe = r.position_rms, r.column("max_pos_err")
    tilt = r.metrics.max_tilt
    p = lambda v, q: float(np.percentile(v, q))  # noqa: E731
    return {
        "controller": controller, "gains": gains_label, "scenario": scenario,
        "flights": len(r), "diverged": int(r.diverged.sum()),
        "pos_rms_p50": p(pos, 50), "pos_rms_p95": p(pos, 95), "pos_rms_max": float(pos.max()),
        "max_pos_err_p50": p(mpe, 50), "max_pos_err_p95": p(mpe, 95),
        "max_pos_err_max": float(mpe.max()), "max_tilt_deg": float(tilt.max()),
        "energy_j_mean": float(r.column("energy_j").mean()),
    }  # fmt: skip


@dataclasses.dataclass
class CompareResult:
    """A comparison: one row per controller, gains set and scenario (:data:`ROW_FIELDS`),
    and every scenario-2 sweep by controller and gains label."""

    rows: list  # dicts of ROW_FIELDS
    spec: SweepSpec  # the scenario-2 draws every controller flew
    sweeps: dict = dataclasses.field(default_factory=dict)  # {(controller, label): SweepResult}
    fields: tuple = ROW_FIELDS

    def sweep(self, controller: str, gains: str = "default") -> SweepResult:
        """The scenario-2 sweep of ``controller`` with the gains set labelled ``gains``."""
        if (controller, gains) not in self.sweeps:
            fail("controller, gains", (controller, gains),
                 f"one of {', '.join(f'{c}/{g}' for c, g in self.sweeps)}")  # fmt: skip
        return self.sweeps[controller, gains]

    @property
    def pos_rms(self) -> dict:
        """Per-flight position rms [m] of every scenario-2 sweep, by (controller, label)."""
        return {k: r.position_rms for k, r in self.sweeps.items()}

    @property
    def envelopes(self) -> dict:
        """The recorded error envelopes by (controller, label) (empty with envelope 0)."""
        return {k: r.envelope for k, r in self.sweeps.items() if r.envelope is not None}

    def to_pandas(self):
        """The rows as a pandas DataFrame (needs pandas: the ``jupyter`` extra)."""
        try:
            import pandas as pd
        except ImportError:  # pragma: no cover - depends on the environment
            raise ImportError("CompareResult.to_pandas needs pandas: pip install "
                              "'quadjax[jupyter]' (or pip install pandas)") from None  # fmt: skip
        return pd.DataFrame(self.rows, columns=list(self.fields))


def check_compare(controllers, count, duration, inertia_spread, base_seed, envelope) -> SweepSpec:
    """:func:`compare`'s settings checked (before anything is built or written): the
    controllers' names, the duration, and the sweep's spec, which is returned."""
    if not controllers:
        fail("controllers", controllers, "at least one controller name")
    for c in controllers:
        get_controller(c)
    if duration is not None:
        SimConfig(duration=duration)  # its range, named duration
    return SweepSpec(count, inertia_spread, base_seed=base_seed, envelope=envelope)


def compare(
    controllers,
    gains: dict | None = None,
    *,
    count: int = 1000,
    duration: float | None = None,
    inertia_spread: float = 0.4,
    base_seed: int = HELD_OUT_SEED,
    envelope: int = 64,
    scenario3_duration: float | None = None,
    vehicle=None,
    progress: bool = False,
) -> CompareResult:
    """Run every controller in ``controllers`` with each gains set of ``gains`` (``{label:
    {controller: gains or None}}``; None: its defaults; default ``{"default": {}}``) on
    scenario 2 and scenario 3. ``duration`` and ``scenario3_duration`` default to the
    scenarios' own (60 s and 40 s). ``vehicle``: the airframe every flight flies
    (:func:`quadjax.loop.scenarios.with_vehicle`; default the paper's)."""
    gains = {"default": {}} if gains is None else gains
    spec = check_compare(controllers, count, duration, inertia_spread, base_seed, envelope)
    rows, sweeps = [], {}
    for label, per_controller in gains.items():
        for c in controllers:
            g = per_controller.get(c)
            sc2 = build(2, duration=duration, controller=c, gains=g, vehicle=vehicle)
            r = run_sweep(sc2, spec, progress=progress)
            sweeps[c, label] = r
            rows.append(_row(c, label, 2, r))
            m3 = flight_metrics(
                build(3, controller=c, gains=g, duration=scenario3_duration, vehicle=vehicle)
            )
            one = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], m3)
            table3 = metrics_table([0], 0, [[1.4, 1.4, 1.4, 1.0]], one)  # one flight
            rows.append(_row(c, label, 3, SweepResult(table3, {}, SweepSpec(1, 0.0), c)))
    return CompareResult(rows, spec, sweeps)
