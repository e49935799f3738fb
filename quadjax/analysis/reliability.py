r"""Failure probabilities of flights: subset simulation and plain Monte Carlo
(:mod:`quadjax.analysis.estimators`, chosen by ``auto``), and, for experts, FORM and importance
sampling around the design point.

The space is the standard-normal one of :mod:`quadjax.loop.disturbance`: the normals ``u``
that drive the gusts and the sensor noise, and one normal ``z_f`` per perturbation factor,
mapped to the sweep's uniform factor by its CDF, :math:`f = 1 + F (2 \Phi(z_f) - 1)`. So
every flight of a sweep is a standard-normal point :math:`z`, and a failure event is the
region where a limit state :math:`g(z) \ge 0`:

- ``diverged``: :math:`g = \mathrm{flip\_index} - 1` (the flight flipped, left the bound or
  turned non-finite);
- ``tilt:DEG``: :math:`g = \mathrm{max\_tilt} - \mathrm{DEG}` (or diverged);
- ``error:M``: :math:`g = \mathrm{max\_pos\_err} - M` (or diverged).

The estimators, each with a 95 % interval and the flights it simulated:

- **auto** (the default) and **subset**: :func:`quadjax.analysis.estimators.estimate_probability`
  on the flight's own standard-normal point (some 50,000 coordinates for a 10 s flight):
  a pilot of plain Monte Carlo, continued as Monte Carlo where it extrapolates to 30 or
  more failures in the budget, as subset simulation otherwise. Its margin is continuous,
  so intermediate levels exist: ``tilt:DEG`` is the max tilt minus DEG, ``error:M`` the
  max position error minus M, ``diverged`` is ``flip_index - 1``, and a diverged flight's
  margin is :math:`+\infty`. This is the estimate to read: it does not assume that
  failures sit near one point. Each level is one batched rollout per move of its chains.

- **mc**, plain Monte Carlo on the sweep's flights (:func:`quadjax.analysis.sweep.run_sweep`:
  chunks, devices, processes): :math:`\hat p = k / N`, Wilson's score interval. It needs
  about :math:`10 / p` flights for a usable estimate.
The two below estimate **the failure mode around the design point**, not p: where failures
come from the aggregate of a typical draw (this loop's tilt events, whose failing flights
have the norm of any draw, about 224), they can be orders of magnitude low with a tight
interval.

- **form**, the first-order reliability method: the design point :math:`z^*` is the most
  likely failing point, the one nearest the origin on :math:`g = 0`, found by the
  Hasofer-Lind-Rackwitz-Fiessler iteration (a damped step to the linearised surface,
  from the gradient of :math:`g` through the whole flight), several starts in one batch;
  :math:`\hat p = \Phi(-\beta)`, :math:`\beta = \lVert z^* \rVert`. FORM has no sampling
  interval; it is exact for a flat boundary and unreliable where the boundary curves
  strongly or the failure region has several parts (then it sees only the nearest), and
  the interval given is the importance-sampling check's when one is run.
- **is**, importance sampling with the proposal :math:`N(z^*, I)` (the design point of
  FORM, which costs its own gradient flights, counted): the sweep's own draws
  :math:`z_i` shifted, :math:`x_i = z_i + z^*`, weighted by
  :math:`w_i = \varphi(x_i) / \varphi(x_i - z^*) = \exp(-z^* \cdot z_i - \lVert z^*
  \rVert^2 / 2)`. The estimate :math:`\hat p = \frac1N \sum_i 1[g(x_i) \ge 0] w_i` is
  unbiased for any :math:`z^*`; its variance is estimated from the same samples, the
  interval is the normal one, and the effective sample size :math:`(\sum w)^2 / \sum w^2`
  of the failing samples says how many of them carry it. It is efficient when the failure
  region sits around one design point; with several, it misses the others' share (a
  mixture proposal would be the cure). The interval is the normal one, nominal only when
  the weights are well behaved: with the proposal at the design point of a flat boundary
  it covers at 95 % (tested); off it the weights are heavy-tailed and the interval
  covers less at a few hundred samples (73 % in the test with the mean 2.1 beta off).
  A run with no failing sample gives no interval: the proposal missed the failure
  region.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.results import Result, pandas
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
from quadjax.analysis import estimators, sampling
from quadjax.analysis.design_point import around_design_point, hlrf_step, is_estimate  # noqa: F401 - the IS helpers' API
from quadjax.analysis.estimators import wilson
from quadjax.analysis.flight_space import flight_limit_state, limit_state, margin, parse_event  # noqa: F401
from quadjax.analysis.sweep import SweepSpec, describe, run_sweep
from quadjax.loop import disturbance as dist
from quadjax.loop.checks import check_gradient_duration
from quadjax.loop.scenarios import Scenario

METHODS = ("auto", "subset", "mc", "form", "is")
CHECKPOINT = "estimate.npz"  # auto and subset's state in --out, for --resume


@dataclasses.dataclass(frozen=True)
class FailureSpec(Spec):
    """What to estimate, how, and with how many flights (validated on construction)."""

    event: str = spec_field(
        "diverged",
        "diverged, tilt:DEG (max tilt above DEG) or error:M (max "
        "position error after the transient above M)",
    )
    method: str = spec_field(
        "auto",
        "auto (plain Monte Carlo where a pilot sees enough failures, subset "
        "simulation otherwise), subset, mc; for experts, the failure mode around the "
        "design point only: form (Phi(-beta)) or is (importance sampling around it)",
        choices=METHODS,
    )
    flights: int = spec_field(
        10_000,
        "flights of the estimate: auto and subset's whole budget, every level "
        "and move included (form and is: their search is counted on top)",
    )
    inertia_spread: float = inertia_spread_field()
    mass_spread: float = mass_spread_field()
    seed: int = seed_field()
    form_starts: int = 8  # HL-RF iterations run in one batch from this many starts
    form_iterations: int = 8
    p0: float = 0.1  # subset simulation's conditional probability per level
    levels: int = 7  # subset simulation's level size is planned for this many levels

    def __post_init__(self):
        parse_event(self.event)
        if self.method not in METHODS:
            fail("method", self.method, f"one of {', '.join(METHODS)}")
        self._check("flights", check_count, 10**9)
        self._check("form_starts", check_count, 4096)
        self._check("form_iterations", check_count, 1000)
        self._check("levels", check_count, 40, " (p0^40 is below any probability a flight has)")
        for name in ("inertia_spread", "mass_spread"):
            self._check(name, check_range, 0.0, 1.0)
        self._seed("seed")
        self._check("p0", check_range, 0.01, 0.5)
        if self.method in ("auto", "subset") and self.flights < 100:
            fail("flights", self.flights, "at least 100 for auto and subset (a level of "
                 "10 chains of 10 flights)")  # fmt: skip

    @property
    def spreads(self) -> np.ndarray:
        return sampling.spreads(self.inertia_spread, self.mass_spread)


def running(result: dict, points: int = 40) -> list:
    """The estimate and interval after each of ``points`` prefixes of the estimate's
    flights: ``[(flights simulated, p, lo, hi)]`` (the figure's curve)."""
    if result.get("levels") and result["method"] == "subset":  # one point per level
        rows, p = [], 1.0
        for lv in result["levels"][:-1]:
            p *= lv["p_conditional"]
            rows.append((lv["flights"], p, np.nan, np.nan))
        if result["p"] is not None:
            rows.append((result["flights"], result["p"], result["ci_low"], result["ci_high"]))
        return rows
    tr = result.get("trace")
    if tr is None:  # FORM: one point
        return [(result["flights"], result["p"], result["p"], result["p"])]
    failed = np.asarray(tr["failed"], bool)
    extra = result["flights"] - len(failed)  # FORM's search, before the first sample
    rows = []
    for n in np.unique(np.linspace(max(2, len(failed) // points), len(failed), points).astype(int)):
        if "log_w" in tr:
            e = is_estimate(failed[:n], tr["log_w"][:n])
            hi = e["ci_high"] if e["ci_high"] is not None else np.nan
            rows.append((int(n + extra), e["p"], e["ci_low"], hi))
        else:
            k = int(failed[:n].sum())
            rows.append((int(n + extra), k / n, *wilson(k, int(n))))
    return rows


def _rare_event(sc: Scenario, spec: FailureSpec, progress: bool, out, resume: bool) -> dict:
    """auto and subset: :func:`quadjax.analysis.estimators.estimate_probability` on the flights."""
    ns = int(round(1 / spec.p0))
    nc = estimators.level_size(spec.flights, spec.p0, spec.levels) // ns
    devices = jax.device_count()
    chunk = max(devices, nc - nc % devices)
    g, dim, unflatten, _ = flight_limit_state(sc, spec, chunk)
    say = (lambda text: print(f"  {text}", flush=True)) if progress else None
    est = estimators.estimate_probability(
        g, dim, method=spec.method, flights=spec.flights, seed=spec.seed, p0=spec.p0,
        levels=spec.levels, progress=say, resume=resume,
        checkpoint=None if out is None else Path(out) / CHECKPOINT,
        problem=json.dumps({"scenario": describe(sc), "spec": dataclasses.asdict(spec)},
                           sort_keys=True, default=str),
    )  # fmt: skip
    out = est.to_dict()
    out["worst"] = None if est.worst_u is None else unflatten(est.worst_u)
    if est.trace is not None:
        out["trace"] = {"failed": est.trace}
    return out


@dataclasses.dataclass(frozen=True)
class FailureProbability(Result):
    """A failure probability, its 95 % interval (None where the method cannot back one)
    and what it rests on; the fields are summary.json's keys."""

    p: float | None
    ci_low: float | None
    ci_high: float | None
    flights: int  # every flight simulated, searches, levels and moves included
    method: str  # what ran: mc, subset, form or is
    event: str
    requested: str | None = None  # what was asked for (auto: the method it chose)
    reason: str | None = None  # why that method ran (auto and subset)
    wall_s: float | None = None
    cov: float | None = None
    failures: int | None = None
    levels: tuple = ()  # subset simulation: one dict per level
    worst_g: float | None = None  # the largest margin seen (auto and subset)
    worst: dist.Disturbance | None = dataclasses.field(default=None, repr=False)
    beta: float | None = None  # form and is: the design point's distance
    design_g: float | None = None
    design_flights: int | None = None
    design_converged: bool | None = None
    design_point: dict | None = dataclasses.field(default=None, repr=False)
    ess: float | None = None  # is: the failing samples' effective size
    se: float | None = None
    trace: dict | None = dataclasses.field(default=None, repr=False)  # per-flight flags

    @classmethod
    def of(cls, d: dict) -> FailureProbability:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def to_pandas(self):
        """Subset simulation's levels (threshold, conditional p, gamma, acceptance, flights),
        or one row of the estimate."""
        rows = [dict(lv) for lv in self.levels] or [
            {k: self[k] for k in ("p", "ci_low", "ci_high", "flights", "method")}]  # fmt: skip
        return pandas().DataFrame(rows)


def failure_probability(sc: Scenario, spec: FailureSpec | None = None, *,
                        progress: bool = False, chunk: int = 256, out=None,
                        resume: bool = False) -> FailureProbability:  # fmt: skip
    """Estimate the probability of ``spec.event`` under the sweep's distribution with
    ``spec.method`` (see the module docstring), as a :class:`FailureProbability`. Plain
    Monte Carlo runs :func:`quadjax.analysis.sweep.run_sweep`, with ``out`` and ``resume`` as
    there (its chunks are kept and reused)."""
    return FailureProbability.of(_estimate(sc, spec, progress, chunk, out, resume))


def _estimate(sc: Scenario, spec: FailureSpec | None, progress: bool, chunk: int, out,
              resume: bool) -> dict:  # fmt: skip
    """The estimate as a dict of :class:`FailureProbability`'s fields (``trace`` holds each
    estimate flight's ``failed`` flag and, for IS, its ``log_w``)."""
    spec = FailureSpec() if spec is None else spec
    if not isinstance(spec, FailureSpec):
        fail("spec", spec, "a quadjax.analysis.reliability.FailureSpec")
    event = parse_event(spec.event)
    if spec.method in ("form", "is"):  # a design-point search by gradient
        check_gradient_duration(sc.config)
    t0 = time.perf_counter()
    base = {"method": spec.method, "event": spec.event}
    if spec.method in ("auto", "subset"):
        r = _rare_event(sc, spec, progress, out, resume)
        return {**r, "event": spec.event, "requested": spec.method,
                "wall_s": time.perf_counter() - t0}  # fmt: skip
    if spec.method == "mc":
        r = run_sweep(sc, SweepSpec(spec.flights, spec.inertia_spread, spec.mass_spread,
                                    base_seed=spec.seed), progress=progress, out=out,
                      resume=resume)  # fmt: skip
        m = jax.tree_util.tree_map(jnp.asarray, r.metrics)
        failed = np.asarray(limit_state(m, event)[1])
        k = int(failed.sum())
        lo, hi = wilson(k, spec.flights)
        return {**base, "p": k / spec.flights, "ci_low": lo, "ci_high": hi,
                "flights": spec.flights, "failures": k, "wall_s": time.perf_counter() - t0,
                "trace": {"failed": failed}}  # fmt: skip
    return around_design_point(sc, spec, base, t0, progress, chunk)
