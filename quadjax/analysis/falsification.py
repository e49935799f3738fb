r"""Worst cases by gradient: the disturbance that drives a failure margin highest.

The search space is the sweep's, made explicit (:class:`~quadjax.loop.disturbance.Disturbance`):

- the factors of the inertia (x, y, z) and mass, inside the sweep's box
  :math:`[1 - F, 1 + F]`;
- every standard normal that drives the gust filters and the sensor noise, stacked in one
  vector :math:`u`, inside the ball :math:`\lVert u \rVert \le \beta`.

What the ball means: a flight's normals inside :math:`\lVert u \rVert \le \beta` add up
to a coherent push of at most :math:`\beta` standard deviations, shaped in time and
direction to hurt this controller most. A random flight of 10 s has :math:`\lVert u
\rVert \approx 224` (50,000 normals), far outside the ball. The result is *the worst flight
found* and the ball's radius; it is no probability bound. "No failure inside the ball"
would bound p by :math:`\Phi(-\beta)` only if the failure region were a half-space, and
this loop's failures come from the aggregate of a typical draw instead (docs/robustness.md
measures it: tilt above the ball's worst in 6 of 100,000 random flights). For the
probability, use :func:`quadjax.failure_probability`.

``around="draws"`` searches near typical flights instead: the starts are the worst flights
of the random batch, not scaled, and each stays within :math:`\lVert u - u_{start} \rVert
\le R` (``radius``) and the factors' box: a random flight plus a coherent push of R
standard deviations.

The margins (:data:`MARGINS`) are in the metrics table's units: ``max_tilt`` [deg],
``max_pos_err`` [m] (after the transient), ``pos_rms`` [m], and ``divergence``, the smooth
distance to divergence ``flip_index`` of :mod:`quadjax.loop.metrics` (a log-sum-exp over the
flight of the tilt over the flip limit; 1 or more: flipped or diverged).

The method: multi-start, batch-parallel projected gradient ascent.

1. A random batch (``explore`` of the budget) from the sweep's distribution; the starts
   are the factors of its worst flights with their normals scaled into the ball, plus the
   gradient's direction at the origin (no gust, nominal plant) taken to the ball's surface
   (``around="draws"``: its worst flights as they are, the centres of their balls).
2. Every start climbs at once. Per step, one batch-last rollout and its gradient of all
   starts, each start's gradient normalised (the normals' and, apart, the factors'), then a
   line search along it in one forward batch: ``trials`` points per start, at
   :math:`2^{(trials - 1)/2 - i}` times its step length (five trials: 4, 2, 1, 1/2 and
   1/4), each projected back onto the ball and into the box. The step length is a
   fraction of the ball's radius and of the box's half-width, ``lr`` to begin with (the
   origin's longest first trial reaches the ball's surface). A start moves to its best
   trial where that beats it, and its step length becomes that trial's; where none does,
   it stays and its step length shrinks fourfold.
3. The worst point seen (diverged first, then the margin) is flown once more by the
   replay path, :func:`replay`, whose numbers are the result. The ascent stops at the first
   diverged flight (nothing is worse), the budget's rest unspent.

The budget counts flights simulated, the same way for the search and for random
sampling: a flight whose gradient is taken counts once, and so does a trial. A gradient
flight of the starts' small batch costs about 13 flights of a large sweep, a trial less
than one, which is why the line search is forward flights: at the defaults (16 starts, 5
trials) a step's 96 flights cost 1.4 times its 16 gradients alone
(docs/performance.md#worst-case). The random batch and the trials are one compiled
program (the random batch is flown in batches of ``starts x trials``, rounded up to whole
ones), so a new budget compiles nothing.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import layout
from quadjax._base.compiling import (
    compile_beside,
    jit,
    quick_compile_options,
    quick_compile_pays,
)
from quadjax._base.progress import Progress
from quadjax._base.results import pandas
from quadjax._base.sharding import constrain_last, shard_last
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
from quadjax.analysis import sampling
from quadjax.analysis.sampling import draw_disturbance, stream_seed
from quadjax.analysis.sweep import SweepSpec, run_sweep
from quadjax.loop import disturbance as dist
from quadjax.loop.checks import check_gradient_duration
from quadjax.loop.closed_loop import rollout
from quadjax.loop.metrics import MARGINS, Margin, Metrics  # noqa: F401 - the search's margins
from quadjax.loop.scenarios import Scenario
from quadjax.params import as_arrays

#: Random draws of the search's exploration batch use this stream of the seed, so they
#: never repeat the sweep's flights with the same seed.
EXPLORE_STREAM = 0xBAD
#: The line search's points per start and step where the spec does not say: measured on
#: scenario 2 (docs/robustness.md#the-method), 3, 4 and 5 find the same worst flights at an
#: equal budget, and 5 spends the most of it on forward flights.
TRIALS = 5
AROUND = ("origin", "draws")


@dataclasses.dataclass(frozen=True)
class WorstCaseSpec(Spec):
    """What a worst-case search does (validated on construction)."""

    margin: str = spec_field(
        "max_tilt",
        "what to maximise: " + "; ".join(f"{m.name} ({m.doc})" for m in MARGINS.values()),
        choices=tuple(MARGINS),
    )
    beta: float = spec_field(
        4.75,
        "radius of the ball of the driving standard normals around the origin "
        "(a coherent push of at most beta standard deviations; no probability bound)",
    )
    around: str = spec_field(
        "origin",
        "origin (the ball ||u|| <= beta) or draws (the worst flights of the random "
        "batch, each within ||u - u_start|| <= radius)",
        choices=AROUND,
    )
    radius: float = spec_field(3.0, "around draws: the push's radius R around each start")
    inertia_spread: float = inertia_spread_field()
    mass_spread: float = mass_spread_field()
    budget: int = spec_field(
        512, "flights simulated (a flight whose gradient is taken counts once, as a trial does)"
    )
    starts: int = spec_field(16, "ascents run in one batch")
    trials: int | None = spec_field(
        None,
        f"points of each start's line search per step, centred geometrically on its step "
        f"length (5: 4, 2, 1, 1/2, 1/4 times it; default: {TRIALS}, fewer where the "
        f"budget holds no step of {TRIALS})",
        type=int,
    )
    explore: float = 0.25  # share of the budget spent on the random batch
    lr: float = 0.3  # first step, as a fraction of beta and of the box's half-width
    seed: int = seed_field()

    def __post_init__(self):
        if self.margin not in MARGINS:
            fail("margin", self.margin, f"one of {', '.join(MARGINS)}")
        self._check("beta", check_range, 0.0, 40.0)
        self._check("radius", check_range, 0.0, 40.0)
        if self.around not in AROUND:
            fail("around", self.around, f"one of {', '.join(AROUND)}")
        for name in ("inertia_spread", "mass_spread"):
            self._check(name, check_range, 0.0, 1.0)
        self._check("budget", check_count, 10**7)
        self._check("starts", check_count, min(self.budget, 4096), " (at most the budget)")
        if self.trials is None:  # the most trials, up to TRIALS, that leave a step
            fits = [t for t in range(TRIALS, 0, -1) if self._steps(t) >= 1]
            object.__setattr__(self, "trials", fits[0] if fits else 1)
        self._check("trials", check_count, 16)
        self._check("explore", check_range, 0.0, 1.0)
        self._check("lr", check_range, 0.0, 2.0, lo_open=True)
        self._seed("seed")
        if self.steps < 1:
            fail("budget", self.budget, f"at least {self.explore_count + self.step_flights} "
                 f"flights: the random batch ({self.explore_count}) and one step of "
                 f"{self.starts} starts ({self.step_flights}: their gradients and "
                 f"{self.trials} trials each)")  # fmt: skip

    def _explore_count(self, trials: int) -> int:
        wanted = max(self.starts, int(round(self.explore * self.budget)))
        batch = self.starts * trials
        return -(-wanted // batch) * batch

    def _steps(self, trials: int) -> int:
        return (self.budget - self._explore_count(trials)) // (self.starts * (1 + trials))

    @property
    def trial_count(self) -> int:
        """``trials``, as ``__post_init__`` resolved it (never None after it)."""
        assert self.trials is not None
        return self.trials

    @property
    def batch(self) -> int:
        """Flights of one forward batch: a step's trials, and the random batch's parts."""
        return self.starts * self.trial_count

    @property
    def explore_count(self) -> int:
        """The random batch: ``explore`` of the budget (at least the starts), rounded up to
        whole forward batches."""
        return self._explore_count(self.trial_count)

    @property
    def step_flights(self) -> int:
        """Flights of one ascent step: every start's gradient and its trials."""
        return self.starts * (1 + self.trial_count)

    @property
    def steps(self) -> int:
        """Ascent steps after the random batch, within the budget."""
        return self._steps(self.trial_count)

    @property
    def spreads(self) -> np.ndarray:
        return sampling.spreads(self.inertia_spread, self.mass_spread)


class WorstCase(NamedTuple):
    """The worst point found and how it was found."""

    disturbance: dist.Disturbance  # one flight (batch shape ())
    margin: float  # the margin of its replay, in MARGINS[margin_name]'s unit
    margin_name: str
    diverged: bool
    metrics: dict | None  # every metric of the replay (quadjax.analysis.statistics.to_python)
    flights: int  # flights simulated by the search
    wall_s: float  # the search's wall time, compilation included
    compile_s: float  # both programs' compilation (side by side) and the first step
    history: list  # per step: the best margin so far, the flights so far
    explore_worst: float  # the worst margin of the exploration batch
    norm: float  # ||u|| of the worst point (<= beta around the origin)
    push: float  # ||u - u_start|| of the worst point (around draws: <= radius; else = norm)

    def to_pandas(self):
        """The search's history: per step, the flights so far and the worst margin found."""
        return pandas().DataFrame(self.history)


def _margin_and_flag(metrics: Metrics, name: str):
    return MARGINS[name].of(metrics), metrics.diverged


def _rank(margin, diverged) -> np.ndarray:
    """Order of badness: a diverged flight beats any margin (in NumPy: the search ranks on
    the host)."""
    return np.where(np.asarray(diverged), np.inf, np.asarray(margin))


def project(d: dist.Disturbance, s, beta, spreads, centre: dist.Disturbance | None = None):
    """Normals onto the ball ||u - centre|| <= beta (per flight; no centre: the origin),
    box coordinates into [-1, 1]; the factors follow from the coordinates."""
    names = leaf_names(d)
    at = (lambda n: 0.0) if centre is None else (lambda n: getattr(centre, n))  # noqa: E731
    offset = d._replace(**{n: getattr(d, n) - at(n) for n in names})
    scale = jnp.minimum(1.0, beta / jnp.maximum(dist.norm(offset), 1e-30))
    d = d._replace(**{n: at(n) + getattr(offset, n) * scale for n in names})
    s = jnp.clip(s, -1.0, 1.0)
    return d._replace(factors=1.0 + spreads[:, None] * s), s


def normalised(tree):
    """Each flight's part of ``tree`` divided by its Euclidean norm over the tree's leaves."""
    leaves = jax.tree_util.tree_leaves(tree)
    b = leaves[0].shape[-1]
    sq = sum(jnp.sum(x.reshape((-1, b)) ** 2, axis=0) for x in leaves)
    inv = 1.0 / jnp.maximum(jnp.sqrt(sq), 1e-30)
    return jax.tree_util.tree_map(lambda x: x * inv, tree)


def _objective(normals, s, params, spreads, template, *, ref_fn, config, name):
    d = template._replace(**normals, factors=1.0 + spreads[:, None] * s)
    _, _, m = rollout(params, d, ref_fn, config, remat=True)
    margin, diverged = _margin_and_flag(m, name)
    return jnp.sum(margin), (margin, diverged)


#: The margins and their gradients in the normals and the box coordinates: compiled once
#: per (reference, config, margin); gains, factors, beta, seeds and budgets are traced.
margin_and_grad = jit(
    jax.value_and_grad(_objective, argnums=(0, 1), has_aux=True),
    static_argnames=("ref_fn", "config", "name"),
)
#: ... compiled for a short search (:func:`quadjax._base.compiling.quick_compile_pays`, the
#: tuning step's rule: LLVM at -O1), as its few steps do not repay -O3.
margin_and_grad_quick = jit(
    jax.value_and_grad(_objective, argnums=(0, 1), has_aux=True),
    static_argnames=("ref_fn", "config", "name"), options=quick_compile_options,
)  # fmt: skip


@jit(static_argnames=("ref_fn", "config", "name"))
def _margins(params, d, *, ref_fn, config, name):
    return _margin_and_flag(rollout(params, d, ref_fn, config)[2], name)


def leaf_names(d: dist.Disturbance) -> tuple:
    return tuple(n for n in ("gust_init", "gust", "sensor") if getattr(d, n) is not None)


def search(sc: Scenario, spec: WorstCaseSpec, *, progress: bool = False) -> WorstCase:
    """Run the search of the module docstring on scenario ``sc``. The result's ``margin``,
    ``diverged`` and ``metrics`` are the search's own evaluation of its worst point (in a
    batch); :func:`quadjax.app.api.worst_case` flies it again alone, as a replay does."""
    if not isinstance(spec, WorstCaseSpec):
        fail("spec", spec, "a quadjax.analysis.falsification.WorstCaseSpec")
    check_gradient_duration(sc.config)
    t_start = time.perf_counter()
    params = as_arrays(sc.params)
    cfg = sc.config.replace(record_every=0)
    spreads = jnp.asarray(spec.spreads, jnp.result_type(float))
    static = {"ref_fn": sc.ref_fn, "config": cfg, "name": spec.margin}
    bar = Progress(spec.budget, progress, unit="flight")
    origin = dist.zeros(params, cfg, (spec.starts,))
    quick = quick_compile_pays(spec.steps * spec.starts * cfg.n_steps)
    value_and_grad = margin_and_grad_quick if quick else margin_and_grad

    def grad_fn(u, s):
        return value_and_grad(u, s, params, spreads, origin, **static)

    def prepare():  # the ascent's gradient, at the starts' shapes and placement
        u0 = shard_last({n: getattr(origin, n) for n in leaf_names(origin)})
        s0 = shard_last(jnp.zeros((4, spec.starts), spreads.dtype))
        value_and_grad.lower(u0, s0, params, spreads, origin, **static).compile()

    u, s, centre, explore_worst, forward, compiling_s = _starts(
        params, cfg, spec, spreads, origin, static, prepare, bar
    )
    ascent = _Ascent(
        grad_fn, forward, spec, spreads, centre, dist.zeros(params, cfg, (spec.batch,))
    )
    best, history, first_s = ascent.run(u, s, bar)
    compile_s = compiling_s + first_s
    flights = history[-1]["flights"]
    bar.close()
    best_u, best_s, margin, diverged, j = best
    worst = dist.Disturbance(best_u.get("gust_init"), best_u.get("gust"), best_u.get("sensor"),
                             1.0 + spreads * best_s)  # fmt: skip
    norm = float(dist.norm(worst))
    push = norm if centre is None else float(_push(worst, dist.take(centre, j)))
    return WorstCase(
        worst, margin, spec.margin, diverged, None, flights, time.perf_counter() - t_start,
        compile_s, history, explore_worst, norm, push,
    )  # fmt: skip


def _starts(params, cfg, spec: WorstCaseSpec, spreads, origin, static, prepare, bar) -> tuple:
    """The random batch and the starts of the ascent: ``(u, s, centre, explore_worst,
    forward, compile_s)``. Around the origin the starts are the origin (its first step goes
    to the ball's surface along the gradient) and the worst flights' factors with their
    normals scaled into the ball; around draws, the worst flights as they are, each the
    centre of its own ball. The random batch is flown in forward batches of
    ``spec.batch`` flights, by ``forward``, the program the trials fly too; ``prepare`` (the
    ascent's gradient) is traced and compiled beside it
    (:func:`quadjax._base.compiling.compile_beside`); ``compile_s`` is the time of the two."""
    seed = stream_seed(spec.seed, EXPLORE_STREAM)  # a stream of its own, not the sweep's
    explore_d = draw_disturbance(seed, np.arange(spec.explore_count), spec.inertia_spread,
                                 spec.mass_spread, params, cfg)  # fmt: skip
    parts = [shard_last(dist.take(explore_d, np.arange(i, i + spec.batch)))
             for i in range(0, spec.explore_count, spec.batch)]  # fmt: skip
    t0 = time.perf_counter()
    forward = compile_beside(_margins.lower(params, parts[0], **static), prepare)
    compile_s = time.perf_counter() - t0
    flown = [forward(params, d) for d in parts]  # dispatched together, read after
    margins = np.concatenate([np.asarray(m) for m, _ in flown])
    div = np.concatenate([np.asarray(d) for _, d in flown])
    bar.update(spec.explore_count)
    draws, k = spec.around == "draws", spec.starts
    top = np.argsort(-_rank(margins, div), kind="stable")[: k if draws else k - 1]
    leaves = leaf_names(origin)
    picked = dist.take(explore_d, top)
    half = jnp.maximum(spreads[:, None], 1e-30)
    box = jnp.where(spreads[:, None] > 0, (picked.factors - 1.0) / half, 0.0)
    if draws:
        centre = shard_last(picked)
        u, s = {n: getattr(picked, n) for n in leaves}, box
    else:
        centre = None
        u = {n: jnp.concatenate([getattr(origin, n)[..., :1], getattr(picked, n)], axis=-1)
             for n in leaves}  # fmt: skip
        s = jnp.concatenate([jnp.zeros((4, 1), box.dtype), box], axis=-1)
    d, s = project(origin._replace(**u), s, _radius(spec), spreads, centre)
    u, s = shard_last(({n: getattr(d, n) for n in leaves}, s))
    return u, s, centre, float(np.max(margins)), partial(forward, params), compile_s


def _radius(spec: WorstCaseSpec) -> float:
    return spec.radius if spec.around == "draws" else spec.beta


@jit
def _trials(u, s, g_u, g_s, lengths, radius, spreads, centre, template):
    """The line search's points: for every start (the last axis) and step length
    (``lengths``, shape (trials, starts), fractions of the radius and of the box's
    half-width), the start moved along its normalised gradient and projected, the trials'
    flights ordered trial by trial: ``(box coordinates, disturbance)``."""
    unit_u = normalised(g_u)
    unit_s = g_s / jnp.maximum(jnp.max(jnp.abs(g_s), axis=0, keepdims=True), 1e-30)
    n = lengths.size

    def along(x, unit, scale):  # (..., starts) -> (..., trials x starts)
        moved = x[..., None, :] + scale * lengths * unit[..., None, :]
        return moved.reshape((*x.shape[:-1], n))

    u_t = {name: along(x, unit_u[name], radius) for name, x in u.items()}
    s_t = along(s, unit_s, 2.0)
    repeat = lambda x: jnp.broadcast_to(x[..., None, :], (*x.shape[:-1], *lengths.shape))  # noqa: E731
    centre_t = None if centre is None else jax.tree_util.tree_map(
        lambda x: repeat(x).reshape((*x.shape[:-1], n)), centre)  # fmt: skip
    d, s_t = project(template._replace(**u_t), s_t, radius, spreads, centre_t)
    # split over the devices as the forward batch flies them (XLA replicated them: each
    # device computed every trial, then they were split)
    return constrain_last((s_t, d))


class _Ascent(NamedTuple):
    """Every start's projected gradient ascent with its line search (the module docstring),
    from the starts of :func:`_starts`."""

    grad_fn: Callable  # (normals, box coordinates) -> ((sum, (margins, diverged)), gradients)
    forward: Callable  # a forward batch's disturbance -> (margins, diverged)
    spec: WorstCaseSpec
    spreads: jax.Array
    centre: dist.Disturbance | None
    template: dist.Disturbance  # zeros, one forward batch

    def run(self, u, s, bar) -> tuple:
        """``(best, history, compile_s)``, best the worst point seen ``(normals, box
        coordinates, margin, diverged, start)``. It stops at the first diverged flight,
        which no margin can beat."""
        spec, k = self.spec, self.spec.starts
        multiples = 2.0 ** (
            (spec.trial_count - 1) / 2 - np.arange(spec.trial_count)
        )  # 4, 2, 1, 1/2 ...
        length = np.full(k, spec.lr)
        if self.centre is None:  # the origin: its longest first trial reaches the ball's surface
            length[0] = 1.0 / multiples[0]
        worst = _Worst()
        history, flights, compile_s = [], spec.explore_count, None
        for step in range(spec.steps):
            before = flights
            t0 = time.perf_counter()
            (_, (margin, diverged)), (g_u, g_s) = self.grad_fn(u, s)
            rank = _rank(margin, diverged)
            if compile_s is None:
                compile_s = time.perf_counter() - t0
            worst.see(rank, margin, diverged, u, s, np.arange(k))
            flights += k
            if not worst.diverged:
                lengths = multiples[:, None] * length[None, :]
                s_t, d_t = _trials(u, s, g_u, g_s, jnp.asarray(lengths, s.dtype), _radius(spec),
                                   self.spreads, self.centre, self.template)  # fmt: skip
                u_t = {n: getattr(d_t, n) for n in u}
                m_t, div_t = self.forward(shard_last(d_t))
                rank_t = _rank(m_t, div_t)
                worst.see(rank_t, m_t, div_t, u_t, s_t, np.tile(np.arange(k), spec.trial_count))
                flights += spec.batch
                by_start = rank_t.reshape(spec.trial_count, k)
                pick = np.argmax(by_start, axis=0)
                better = by_start[pick, np.arange(k)] > rank
                length = np.where(better, length * multiples[pick], length / 4)
                take = jnp.asarray(np.where(better, pick * k + np.arange(k), -1))
                u, s = shard_last(_move((u, s), (u_t, s_t), take))
            history.append({"step": step, "flights": flights, "best_margin": worst.margin_so_far,
                            "diverged_found": worst.diverged})  # fmt: skip
            bar.update(flights - before, text=f"worst {spec.margin} {worst.margin_so_far:.4g}")
            if worst.diverged:  # nothing is worse
                break
        return worst.best, history, compile_s


@jit
def _move(here, trials, take):
    """Each start at its trial ``take`` (an index of the trials' flights), or where it is
    (-1)."""

    def one(x, x_t):
        return jnp.where(take >= 0, x_t[..., jnp.maximum(take, 0)], x)

    return constrain_last(jax.tree_util.tree_map(one, here, trials))


class _Worst:
    """The worst flight seen: its rank, ``best`` (normals, box coordinates, margin,
    diverged, start) and the worst margin so far."""

    def __init__(self):
        self.rank, self.best, self.margin_so_far = -np.inf, None, -np.inf

    @property
    def diverged(self) -> bool:
        """Whether a diverged flight has been seen (its rank is +inf, :func:`_rank`)."""
        return bool(np.isposinf(self.rank))

    def see(self, rank, margin, diverged, u, s, starts):
        """A batch of flights ``(normals u, box coordinates s)``, flight i climbed from
        start ``starts[i]``."""
        margin, diverged = np.asarray(margin), np.asarray(diverged)
        self.margin_so_far = max(self.margin_so_far, float(np.max(margin)))
        i = int(np.argmax(rank))
        if rank[i] > self.rank:
            self.rank = rank[i]
            best_u, best_s = layout.take_last((u, s), i)
            self.best = (best_u, best_s, float(margin[i]), bool(diverged[i]), int(starts[i]))


def _push(d: dist.Disturbance, centre: dist.Disturbance):
    """||u - u_centre|| of one flight's normals."""
    diff = [a - b for a, b in zip(dist.normals(d), dist.normals(centre), strict=True)]
    return jnp.sqrt(sum(jnp.sum(x * x) for x in diff))


def random_worst(sc: Scenario, spec: WorstCaseSpec, count: int, seed: int) -> dict:
    """The worst margin of ``count`` random flights of the sweep's distribution, flown by
    :func:`quadjax.analysis.sweep.run_sweep` with base seed ``seed`` (the flights ``quadjax sweep
    --seed SEED`` flies), and its wall time: the baseline at an equal budget."""
    r = run_sweep(sc, SweepSpec(count, spec.inertia_spread, spec.mass_spread, base_seed=seed))
    margin = np.asarray(MARGINS[spec.margin].of(r.metrics), np.float64)
    return {"flights": count, "worst": float(np.max(margin)), "diverged": int(r.summary["diverged"]),
            "wall_s": r.summary["performance"]["wall_s"], "seed": seed}  # fmt: skip
