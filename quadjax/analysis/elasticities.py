r"""Sensitivities: how strongly each physical parameter, gain and disturbance scale moves a
metric, as elasticities over a batch of flights.

For flight :math:`i` and parameter :math:`\theta`, the elasticity is

.. math:: e_{\theta, i} = \frac{\partial \log M_i}{\partial \log \theta}
          = \frac{\theta}{M_i} \frac{\partial M_i}{\partial \theta},

the percent change of the metric per percent change of the parameter: dimensionless, so a
mass and a gain compare. Every parameter is written :math:`\theta e^{\lambda}` with a log
multiplier :math:`\lambda` of its own per flight (zero), so one reverse pass of
:math:`\sum_i M_i` gives every flight's gradient column at once (the flights do not share
a multiplier). The disturbance scales multiply the driving normals of a
:class:`~quadjax.loop.disturbance.Disturbance`: the gust filters are linear, so scaling their
normals scales the gust exactly as the wind's ``scale`` does, and scaling the sensor's
normals scales its noise as ``sensor_std`` does.

The parameters: every field of the plant (the true vehicle; the controller's nominal
model stays as it is), every channel of every gain of the controller, the gust scale and,
with sensor noise on, the noise scale. The flights: the sweep's draws (gusts, inertia
factors in the box) from ``seed``.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.compiling import jit
from quadjax._base.results import Result, pandas
from quadjax._base.sharding import shard_last
from quadjax._base.validation import (
    Spec,
    check_count,
    check_range,
    fail,
    inertia_spread_field,
    mass_spread_field,
    seed_field,
    spec_field,
)
from quadjax.analysis.sampling import draw_disturbance
from quadjax.loop.checks import check_gradient_duration
from quadjax.loop.closed_loop import rollout
from quadjax.loop.metrics import MARGINS, NAMES, TABLE
from quadjax.loop.scenarios import Scenario
from quadjax.params import SUBSYSTEMS, as_arrays

#: Metrics a sensitivity can be taken of: the float metrics of the table, and the margins
#: that combine them.
METRICS = tuple(dict.fromkeys([*(m.name for m in TABLE if m.kind is float), "pos_rms", "max_tilt"]))


def _metric(m, name: str):
    return MARGINS[name].of(m) if name in ("pos_rms", "max_tilt") else getattr(m, name)


@dataclasses.dataclass(frozen=True)
class SensitivitySpec(Spec):
    """Which metric, over how many flights of which distribution."""

    metric: str = spec_field(
        "pos_rms", "the metric (a column of metrics.csv, or pos_rms / max_tilt)", choices=METRICS
    )
    count: int = spec_field(32, "flights (the sweep's draws)", flag="--seeds")
    inertia_spread: float = inertia_spread_field()
    mass_spread: float = mass_spread_field()
    seed: int = seed_field()

    def __post_init__(self):
        if self.metric not in METRICS:
            fail("metric", self.metric, f"one of {', '.join(METRICS)}")
        self._check("count", check_count, 10**6, field="seeds")
        for name in ("inertia_spread", "mass_spread"):
            self._check(name, check_range, 0.0, 1.0)
        self._seed("seed")


def _scaled(params, d, lam):
    """``params`` and ``d`` with every parameter times ``exp(lam[...])`` (per flight)."""
    plant = params.plant._replace(
        **{k: getattr(params.plant, k) * jnp.exp(lam["plant"][k]) for k in lam["plant"]}
    )
    gains = params.gains._replace(
        **{k: getattr(params.gains, k)[:, None] * jnp.exp(lam["gains"][k]) for k in lam["gains"]}
    )
    d = d._replace(
        gust_init=None if d.gust_init is None else d.gust_init * jnp.exp(lam["gust"]),
        gust=None if d.gust is None else d.gust * jnp.exp(lam["gust"]),
        sensor=None if d.sensor is None else d.sensor * jnp.exp(lam["sensor"]),
    )
    return params._replace(plant=plant, gains=gains), d


@dataclasses.dataclass(frozen=True)
class Sensitivity(Result):
    """Elasticities of a metric over a batch of flights, ranked by the size of their mean."""

    metric: str
    unit: str
    rows: list  # [{"parameter", "value", "mean", "std"}], ranked by |mean|
    per_flight: dict  # parameter -> (flights,) elasticities
    values: np.ndarray  # (flights,) the metric
    flights: int
    used: int  # flights with a healthy, nonzero metric
    wall_s: float
    spec: SensitivitySpec

    def to_pandas(self):
        """The ranked table: parameter, value, mean and std of the elasticity."""
        return pandas().DataFrame(self.rows)


def sensitivity(sc: Scenario, spec: SensitivitySpec | None = None) -> Sensitivity:
    """Elasticities of ``spec.metric`` over ``spec.count`` flights of ``sc``, as a
    :class:`Sensitivity`."""
    spec = SensitivitySpec() if spec is None else spec
    if not isinstance(spec, SensitivitySpec):
        fail("spec", spec, "a quadjax.analysis.elasticities.SensitivitySpec")
    check_gradient_duration(sc.config)
    t0 = time.perf_counter()
    params = as_arrays(sc.params)
    cfg = sc.config.replace(record_every=0)
    dtype = jnp.result_type(float)
    b = spec.count
    idx = np.arange(b)
    # split over the devices, as the CLI sizes its gradient's compilation (gradient_loops_flag)
    d = shard_last(draw_disturbance(spec.seed, idx, spec.inertia_spread, spec.mass_spread,
                                    params, cfg))  # fmt: skip
    zeros = lambda *core: jnp.zeros(core + (b,), dtype)  # noqa: E731
    lam = {
        "plant": {k: zeros() for k in params.plant._fields},
        "gains": {k: zeros(*np.shape(getattr(params.gains, k))) for k in params.gains._fields},
        "gust": zeros() if cfg.wind else None,
        "sensor": zeros() if cfg.sensor_noise else None,
    }
    lam = shard_last({k: v for k, v in lam.items() if v is not None})
    name = spec.metric

    def total(lam):
        p, dd = _scaled(params, d, {"gust": 0.0, "sensor": 0.0, **lam})
        _, _, m = rollout(p, dd, sc.ref_fn, cfg, remat=True)
        values = _metric(m, name)
        return jnp.sum(values), (values, m.diverged)

    (_, (values, diverged)), g = jit(jax.value_and_grad(total, has_aux=True))(lam)
    values, diverged = np.asarray(values, np.float64), np.asarray(diverged)
    ok = ~diverged & (np.abs(values) > 0)
    per_flight, shown = {}, {}
    for k, v in g["plant"].items():
        per_flight[f"plant.{k}"] = np.asarray(v, np.float64)
        shown[f"plant.{k}"] = float(np.asarray(getattr(params.plant, k)))
    for k, v in g["gains"].items():
        v = np.asarray(v, np.float64)
        labels = SUBSYSTEMS if v.shape[0] == len(SUBSYSTEMS) else range(v.shape[0])
        for c, sub in enumerate(labels):
            per_flight[f"gains.{k}[{sub}]"] = v[c]
            shown[f"gains.{k}[{sub}]"] = float(np.asarray(getattr(params.gains, k))[c])
    for k, label in (("gust", "gust scale"), ("sensor", "sensor noise scale")):
        if k in g:
            per_flight[label] = np.asarray(g[k], np.float64)
            shown[label] = 1.0
    rows = []
    for k, grad in per_flight.items():
        e = np.where(ok, grad / np.where(ok, values, 1.0), np.nan)
        per_flight[k] = e
        rows.append({"parameter": k, "value": shown[k], "mean": float(np.nanmean(e)) if ok.any()
                     else float("nan"), "std": float(np.nanstd(e)) if ok.any() else float("nan")})  # fmt: skip
    rows.sort(key=lambda r: -abs(r["mean"]) if np.isfinite(r["mean"]) else 0.0)
    unit = MARGINS[name].unit if name in MARGINS else dict(
        zip(NAMES, (m.unit for m in TABLE), strict=True))[name]  # fmt: skip
    return Sensitivity(name, unit, rows, per_flight, values, b, int(ok.sum()),
                       time.perf_counter() - t0, spec)  # fmt: skip
