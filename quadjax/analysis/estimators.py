r"""Probabilities of rare events in many standard-normal dimensions: plain Monte Carlo and
subset simulation, for any batched limit state.

The problem: ``g`` maps standard normals ``u`` of shape ``(dim, B)`` (batch last, like every
array of the loop) to margins of shape ``(B,)``; the event is :math:`g(u) \ge 0` and
:math:`p = P(g(U) \ge 0)`, :math:`U \sim N(0, I_{dim})`. :func:`estimate_probability`
answers with a :class:`ProbabilityEstimate`: the point, a 95 % interval, the evaluations of
``g`` it spent (its whole budget, every level and move included) and the method's
diagnostics.

**Plain Monte Carlo** (``"mc"``): :math:`\hat p = k / N` with Wilson's score interval,
honest at any p and dimension, and about :math:`10 / p` evaluations for a usable estimate.

**Subset simulation** (``"subset"``; Au and Beck 2001) writes a small p as a product of
larger conditional probabilities, :math:`p = P(F_1) \prod_j P(F_{j+1} | F_j)` with
:math:`F_j = \{g \ge b_j\}` and levels :math:`b_1 < b_2 < \dots < 0` set adaptively so
that each conditional probability is :math:`p_0` (0.1 by default):

1. level 0 is N plain Monte-Carlo samples; :math:`b_1` is their :math:`(1 - p_0)` quantile;
2. the :math:`p_0 N` samples above it seed as many Markov chains, each run for
   :math:`1 / p_0` states, whose stationary law is the standard normal restricted to
   :math:`F_j`; all chains move together, so a move is one batched evaluation of ``g``;
3. repeat until the level's quantile passes 0; then
   :math:`\hat p = p_0^{m} \cdot \#\{g \ge 0\} / N` at level m.

*The move* is the preconditioned Crank-Nicolson step (pCN; the conditional sampling of
Papaioannou, Betz, Zwirglmaier and Straub 2015 with one scale for every coordinate):
:math:`v = \sqrt{1 - \sigma^2}\, u + \sigma \xi`, :math:`\xi \sim N(0, I)`,
:math:`\sigma = \min(1, \lambda)`. It leaves the standard normal invariant in any
dimension (no acceptance ratio to collapse as dim grows), so a chain accepts ``v`` exactly
when :math:`g(v) \ge b_j`. After every move :math:`\lambda` is adapted toward an
acceptance rate of 0.44, :math:`\log\lambda \mathrel{+}= (\hat a - 0.44) / \sqrt{i}`
(Papaioannou et al.'s rule), and carried to the next level. Their per-coordinate scales
:math:`\sigma_k = \min(1, \lambda \hat\sigma_k)`, from the seeds' spread
:math:`\hat\sigma_k`, are *not* used: each seed enters the spread that then moves it, so
its large coordinates are shrunk a little more than its small ones, by about
:math:`1 / N_c` per coordinate; summed over 10,000 coordinates that biased the aggregate
toy (:math:`\lVert u \rVert^2` above a quantile) 2x low at :math:`p = 10^{-3}`, where the
single scale is unbiased (measured: five seeds each).

*The coefficient of variation* follows Au and Beck: level 0's samples are independent,
:math:`\delta_0^2 = (1 - p_0) / (p_0 N)`; a later level's states are correlated along each
chain, :math:`\delta_j^2 = (1 - p_j) / (p_j N) (1 + \gamma_j)`, with
:math:`\gamma_j = 2 \sum_{k \ge 1} (1 - k N_c / N) \rho_j(k)` from the chains' own
indicator autocorrelation :math:`\rho_j(k)`, and :math:`\delta^2 = \sum_j \delta_j^2`
(the levels' estimates taken as uncorrelated, Au and Beck's approximation). *The interval*
is lognormal, :math:`\hat p \exp(\pm 1.96 s)`, :math:`s^2 = \log(1 + \delta^2)`: p is a
product of level estimates, so its log is a sum, and the interval stays positive. The
coverage of this interval is measured on closed-form toys (``tests/test_estimators.py``,
``benchmarks/rare_event_toys.py``).

*The budget.* ``flights`` is the whole budget. Subset simulation plans for ``levels``
levels (7 by default: p down to about 1e-7 at :math:`p_0 = 0.1`): its level size is
:math:`N = \mathrm{flights} / (1 + (1 - p_0)(\mathrm{levels} - 1))`. A rarer event spends
the budget before it reaches :math:`g \ge 0`: the result then has no point and no interval,
only the level reached (``p_level``, the probability of the last threshold, an upper
bound's estimate), and says so.

**auto** (the default) flies level 0 first, as a pilot. Where its failure rate
extrapolates to at least 30 failures in the budget, the rest of the budget continues as
plain Monte Carlo (the pilot's samples included); otherwise subset simulation continues
from the pilot as its level 0. The result's ``reason`` says which and why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import files, layout
from quadjax._base.compiling import jit
from quadjax._base.results import Result
from quadjax._base.validation import ValidationError, check_count, check_range, check_seed, fail

Z95 = 1.959963984540054
METHODS = ("auto", "mc", "subset")
#: the pilot's failures, extrapolated to the budget, above which auto runs plain Monte Carlo
AUTO_MC_FAILURES = 30
TARGET_ACCEPTANCE = 0.44
MC_BATCH = 8192  # plain Monte Carlo's points per evaluation of g, at most  # Papaioannou et al. 2015's choice for conditional sampling


@dataclasses.dataclass(frozen=True)
class ProbabilityEstimate(Result):
    """A failure probability with its 95 % interval (``None`` where the method's
    diagnostics cannot back one) and what it rests on."""

    p: float | None
    ci_low: float | None
    ci_high: float | None
    flights: int  # evaluations of g, every level and move included
    method: str  # "mc" or "subset": what ran
    reason: str  # why that method ran
    cov: float | None = None  # the estimate's coefficient of variation
    failures: int | None = None  # samples with g >= 0 (mc; subset: at its last level)
    levels: tuple = ()  # subset: one dict per level (threshold, p, gamma, acceptance, ...)
    worst_u: np.ndarray | None = dataclasses.field(default=None, repr=False)
    worst_g: float | None = None  # the largest margin seen, at worst_u
    trace: np.ndarray | None = dataclasses.field(default=None, repr=False)  # mc: failed flags

    def to_dict(self) -> dict:
        """The JSON-ready summary (no arrays)."""
        d = {k: v for k, v in super().to_dict().items() if k not in ("worst_u", "trace")}
        d["levels"] = [dict(x) for x in self.levels]
        return d


def wilson(k: int, n: int, z: float = Z95) -> tuple:
    """Wilson's score interval for k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def lognormal_interval(p: float, cov: float, z: float = Z95) -> tuple:
    """The 95 % interval of a positive estimate with coefficient of variation ``cov``,
    its log taken as normal: ``p exp(+-z s)``, ``s^2 = log(1 + cov^2)``."""
    s = math.sqrt(math.log1p(cov * cov))
    return p * math.exp(-z * s), p * math.exp(z * s)


def chain_gamma(ind: np.ndarray) -> float:
    """Au and Beck's correlation factor of a level's indicator ``ind`` (steps, chains):
    :math:`\\gamma = 2 \\sum_{k=1}^{n_s - 1} (1 - k / n_s) \\rho(k)`, with the chains'
    autocorrelation :math:`\\rho(k) = R(k) / R(0)` estimated over all chains."""
    ind = np.asarray(ind, np.float64)
    ns, _ = ind.shape
    p = ind.mean()
    r0 = p * (1 - p)
    if ns < 2 or r0 <= 0:
        return 0.0
    gamma = 0.0
    for k in range(1, ns):
        rk = float(np.mean(ind[: ns - k] * ind[k:])) - p * p
        gamma += 2 * (1 - k / ns) * rk / r0
    return max(gamma, 0.0)


def _unit_columns(grad):
    """Each column over its norm (0 where it is 0 or not finite)."""
    grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
    norm = jnp.sqrt(jnp.sum(grad * grad, axis=0, keepdims=True))
    return jnp.where(norm > 0, grad / jnp.maximum(norm, 1e-30), 0.0)


def _evaluate_with_direction(grad_g, u):
    """The margins of ``u`` (as :func:`_evaluate`) and the unit ascent directions there."""
    margins, grad = grad_g(u)
    out = np.asarray(margins, np.float64).reshape(-1)
    return np.where(np.isnan(out), np.inf, out), _unit_columns(jnp.asarray(grad))


#: A guided move's drift along the unit ascent direction, in units of the step sigma.
GUIDED_DRIFT = 1.0


@jit
def guided_move(key, u, direction, sigma):
    """A gradient-guided pCN candidate: ``v = sqrt(1 - sigma^2) u + sigma xi + h d(u)``, with
    ``d(u)`` the unit ascent direction of the margin at ``u`` and ``h = GUIDED_DRIFT sigma``:
    a push toward the failure region, its asymmetry corrected by Metropolis-Hastings
    (:func:`_guided_log_ratio`). Returns ``(v, v - sqrt(1 - sigma^2) u - h d(u))``."""
    xi = jax.random.normal(key, u.shape, u.dtype)
    fwd = sigma * xi
    return jnp.sqrt(1.0 - sigma * sigma) * u + fwd + GUIDED_DRIFT * sigma * direction, fwd


@jit
def _guided_log_ratio(u, v, fwd, direction_v, sigma):
    """log [phi(v) q(u | v) / (phi(u) q(v | u))] of :func:`guided_move` per chain: the
    standard normal's ratio times the proposal's, ``q(v | u) = N(v; rho u + h d(u), sigma^2)``."""
    rho = jnp.sqrt(1.0 - sigma * sigma)
    bwd = u - rho * v - GUIDED_DRIFT * sigma * direction_v
    prior = -0.5 * (jnp.sum(v * v, axis=0) - jnp.sum(u * u, axis=0))
    return prior + (jnp.sum(fwd * fwd, axis=0) - jnp.sum(bwd * bwd, axis=0)) / (2.0 * sigma * sigma)


@jit
def _propose(key, u, sigma):
    """Every chain's (columns of ``u``) conditional-sampling candidate."""
    xi = jax.random.normal(key, u.shape, u.dtype)
    return jnp.sqrt(1.0 - sigma * sigma) * u + sigma * xi


def _evaluate(g: Callable, u) -> np.ndarray:
    """The margins of ``u`` as float64, NaN counted as failing (+inf: a diverged flight)."""
    out = np.asarray(g(u), np.float64).reshape(-1)
    if out.shape[0] != u.shape[1]:
        fail("g", f"{out.shape[0]} margins for {u.shape[1]} points", "one margin per column")
    return np.where(np.isnan(out), np.inf, out)


@dataclasses.dataclass
class _Worst:
    """The largest margin seen so far and its point."""

    g: float = -math.inf
    u: np.ndarray | None = None

    def see(self, u, gu: np.ndarray):
        j = int(np.argmax(gu))
        if gu[j] > self.g:
            self.g, self.u = float(gu[j]), np.asarray(layout.take_last(u, j))


def level_size(flights: int, p0: float, levels: int) -> int:
    """Subset simulation's samples per level that fit ``levels`` levels in ``flights``."""
    n = int(flights / (1 + (1 - p0) * (levels - 1)))
    return max(n - n % int(round(1 / p0)), int(round(1 / p0)))


def estimate_probability(g: Callable, dim: int, *, method: str = "auto",
                         flights: int = 10_000, seed: int = 0, p0: float = 0.1,
                         levels: int = 7, dtype=None, progress=None,
                         checkpoint=None, resume: bool = False, problem: str = "",
                         grad_g: Callable | None = None) -> ProbabilityEstimate:  # fmt: skip
    """P(g(U) >= 0) for ``U ~ N(0, I_dim)``: ``g`` maps ``u`` of shape ``(dim, B)`` to
    margins ``(B,)`` (NaN counts as failing). ``method``: ``"auto"`` (plain Monte Carlo
    where a pilot sees enough failures, subset simulation otherwise), ``"mc"`` or
    ``"subset"``; ``flights``: the budget of evaluations of ``g``; ``p0``: subset
    simulation's conditional probability per level; ``levels``: the levels its level size
    is planned for; ``progress``: None or a function called with a line of text after each
    level or batch. ``checkpoint``: a file the run saves itself to after every level of
    subset simulation and every batch of Monte Carlo (the next level's seeds, or the flags
    so far); with ``resume`` a run continues from it to the result of an uninterrupted one
    (the same draws: every key is a function of ``seed`` and the level or batch);
    ``problem`` names what ``g`` is, so that another problem's checkpoint is refused.
    ``grad_g``: ``u -> (margins, gradients (dim, B))``; given, subset simulation's chains take
    gradient-guided moves (:func:`guided_move`, each costing a gradient evaluation) instead of
    plain pCN. See the module docstring."""
    if method not in METHODS:
        fail("method", method, f"one of {', '.join(METHODS)}")
    dim = check_count("dim", dim)
    flights = check_count("flights", flights)
    seed = check_seed(seed)
    p0 = check_range("p0", p0, 0.01, 0.5)
    levels = check_count("levels", levels)
    if 1 / p0 != round(1 / p0):
        fail("p0", p0, "1 / an integer (0.1, 0.2, 0.25, ...)")
    dtype = jnp.result_type(float) if dtype is None else dtype
    key = jax.random.key(seed)
    say = progress or (lambda text: None)
    n = min(flights, level_size(flights, p0, levels))  # the pilot: level 0, or MC's batch
    if method == "mc":
        n = min(n, MC_BATCH)
    ckpt = None if checkpoint is None else _Checkpoint(
        Path(checkpoint), {"method": method, "dim": dim, "flights": flights, "seed": seed,
                           "p0": p0, "levels": levels, "dtype": str(np.dtype(dtype)),
                           "problem": problem})  # fmt: skip
    if resume:
        if ckpt is None:
            fail("resume", resume, "a checkpoint to resume from")
        saved = ckpt.load()
        say(f"resumed: {saved['kind']} from {saved['spent']} flights")
        if saved["kind"] == "mc":
            return _monte_carlo(g, dim, key, None, None, flights, dtype, saved["worst"],
                                saved["reason"], say, ckpt, saved)  # fmt: skip
        return _subset(g, key, None, None, flights, p0, saved["worst"], saved["reason"], say,
                       ckpt, saved, grad_g)  # fmt: skip
    worst = _Worst()
    u = jax.random.normal(jax.random.fold_in(key, 0), (dim, n), dtype)
    gu = _evaluate(g, u)
    worst.see(u, gu)
    k = int(np.sum(gu >= 0))
    say(f"pilot: {k} of {n} failing")
    if method == "mc" or (method == "auto" and k * flights / n >= AUTO_MC_FAILURES):
        reason = ("asked for" if method == "mc" else
                  f"the pilot's {k} failures in {n} extrapolate to "
                  f"{k * flights / n:.0f} >= {AUTO_MC_FAILURES} in the budget")  # fmt: skip
        return _monte_carlo(g, dim, key, u, gu, flights, dtype, worst, reason, say, ckpt)
    reason = ("asked for" if method == "subset" else
              f"the pilot's {k} failures in {n} extrapolate to {k * flights / n:.1f} < "
              f"{AUTO_MC_FAILURES} in the budget")  # fmt: skip
    return _subset(g, key, u, gu, flights, p0, worst, reason, say, ckpt, grad_g=grad_g)


def _monte_carlo(g, dim, key, u, gu, flights, dtype, worst, reason, say, ckpt=None, saved=None):
    """Plain Monte Carlo, continuing from the pilot ``(u, gu)`` in batches of its size (or
    from a checkpoint's flags)."""
    if saved is None:
        batch, failed, done = u.shape[1], [gu >= 0], u.shape[1]
    else:
        batch, failed, done = saved["batch"], [saved["failed"]], saved["spent"]
    while done < flights:
        if ckpt is not None:
            ckpt.save("mc", done, worst, reason, {"failed": np.concatenate(failed)},
                      {"batch": batch})  # fmt: skip
        m = min(batch, flights - done)
        u = jax.random.normal(jax.random.fold_in(key, 1 + done // batch), (dim, m), dtype)
        gm = _evaluate(g, u)
        worst.see(u, gm)
        failed.append(gm >= 0)
        done += m
        say(f"monte carlo: {int(sum(f.sum() for f in failed))} failing of {done}")
    failed = np.concatenate(failed)
    k = int(failed.sum())
    lo, hi = wilson(k, flights)
    cov = math.sqrt((1 - k / flights) / k) if k else None
    return ProbabilityEstimate(k / flights, lo, hi, flights, "mc", reason, cov, k,
                               worst_u=worst.u, worst_g=worst.g, trace=failed)  # fmt: skip


def _subset(g, key, u, gu, flights, p0, worst, reason, say, ckpt=None, saved=None, grad_g=None):
    """Subset simulation from level 0's samples ``(u, gu)``, or from a checkpoint's seeds."""
    ns = int(round(1 / p0))  # states per chain
    if saved is None:
        nc = u.shape[1] // ns  # chains (seeds) per level
        lam, rows, spent, log_p, delta2, first = 0.6, [], u.shape[1], 0.0, 0.0, 0
        g_level = gu[None, :]  # (steps, chains) of the current level; level 0: one row of n
    else:
        lam, rows, spent = saved["lambda"], saved["rows"], saved["spent"]
        log_p, delta2, first = saved["log_p"], saved["delta2"], saved["level"] + 1
        seeds, g_seeds, b = jnp.asarray(saved["seeds"]), saved["g_seeds"], saved["threshold"]
        nc = seeds.shape[1]
        u, g_level, lam, acc = _level(g, jax.random.fold_in(key, 10_000 + saved["level"]),
                                      seeds, g_seeds, b, ns, lam, worst, grad_g)  # fmt: skip
        rows[-1].update(acceptance=acc, **{"lambda": lam})
        spent += nc * (ns - 1 + (grad_g is not None))
    for lvl in range(first, 64):
        flat = g_level.reshape(-1)
        order = np.argsort(-flat, kind="stable")
        b = 0.5 * (flat[order[nc - 1]] + flat[order[nc]])
        gamma = 0.0 if lvl == 0 else chain_gamma(g_level >= min(b, 0.0))
        if b >= 0 or not math.isfinite(b):  # the last level: count the failures
            k = int(np.sum(flat >= 0))
            pm = k / flat.size
            delta2 += (1 - pm) / (pm * flat.size) * (1 + gamma)
            p = math.exp(log_p) * pm
            cov = math.sqrt(delta2)
            lo, hi = lognormal_interval(p, cov)
            rows.append(_row(lvl, 0.0, pm, gamma, None, spent))
            say(f"level {lvl}: threshold 0 reached, p = {p:.3g}, {spent} flights")
            return ProbabilityEstimate(p, lo, hi, spent, "subset", reason, cov, k,
                                       tuple(rows), worst.u, worst.g)  # fmt: skip
        delta2 += (1 - p0) / (p0 * flat.size) * (1 + gamma)
        log_p += math.log(p0)
        acc_level = rows[-1]["acceptance"] if rows else None
        rows.append(_row(lvl, float(b), p0, gamma, acc_level, spent))
        say(f"level {lvl}: threshold {b:.4g} (p {math.exp(log_p):.2g}), {spent} flights")
        cost = nc * (ns - 1 + (grad_g is not None))  # the moves (and the seeds' gradients)
        if spent + cost > flights:  # the budget cannot fly another level
            rows[-1]["note"] = "budget spent"
            return ProbabilityEstimate(
                None, None, None, spent, "subset", reason + f"; the budget was spent at "
                f"level {lvl}, whose threshold {b:.4g} is still below 0: p is below about "
                f"{math.exp(log_p):.2g}, and no estimate is backed", None, None,
                tuple(rows), worst.u, worst.g)  # fmt: skip
        seeds = _states_of(order[:nc], u, g_level)
        if ckpt is not None:
            ckpt.save("subset", spent, worst, reason,
                      {"seeds": np.asarray(seeds), "g_seeds": flat[order[:nc]]},
                      {"level": lvl, "threshold": float(b), "lambda": lam, "rows": rows,
                       "log_p": log_p, "delta2": delta2})  # fmt: skip
        u, g_level, lam, acc = _level(g, jax.random.fold_in(key, 10_000 + lvl), seeds,
                                      flat[order[:nc]], b, ns, lam, worst, grad_g)  # fmt: skip
        rows[-1]["acceptance"] = acc
        rows[-1]["lambda"] = lam
        spent += cost
    fail("g", "64 levels without reaching g >= 0", "an event of probability above 0.1^64")


class _Checkpoint:
    """A run's state in one checksummed npz file (:func:`quadjax._base.files.write_checked_npz`)
    owned by the run's settings: another run's file is refused, not resumed."""

    def __init__(self, path: Path, settings: dict):
        self.path = path
        self.owner = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]

    def save(self, kind: str, spent: int, worst: _Worst, reason: str, arrays: dict, meta: dict):
        info = {"kind": kind, "spent": spent, "reason": reason, "worst_g": worst.g, **meta}
        extra = {} if worst.u is None else {"worst_u": np.asarray(worst.u)}
        files.write_checked_npz(self.path, self.owner, meta=np.asarray(json.dumps(info)),
                                **arrays, **extra)  # fmt: skip

    def load(self) -> dict:
        if not self.path.exists():
            raise ValidationError(f"resume: no checkpoint {self.path} (was the run started "
                                  "with this out folder?)", "resume")  # fmt: skip
        try:
            z = files.read_checked_npz(self.path, self.owner)
        except files.DamagedFile as e:
            raise ValidationError(f"resume: the checkpoint {self.path} cannot be resumed "
                                  f"({e.reason}); give the interrupted run's command, or "
                                  "start over with --force", "resume") from None  # fmt: skip
        saved = json.loads(str(z["meta"]))
        saved.update({k: z[k] for k in z if k not in ("meta", "worst_u")})
        saved["worst"] = _Worst(saved.pop("worst_g"), z["worst_u"] if "worst_u" in z else None)
        return saved


def _row(level, threshold, p, gamma, acceptance, spent) -> dict:
    return {"level": level, "threshold": threshold, "p_conditional": p, "gamma": gamma,
            "acceptance": acceptance, "flights": spent}  # fmt: skip


def _states_of(flat_idx, u, g_level):
    """The points of a level's samples ``flat_idx`` (row-major in ``g_level``'s (steps,
    chains)): level 0's ``u`` holds one column per sample, a later level's ``u`` the
    stacked states (steps, dim, chains)."""
    if u.ndim == 2:
        return layout.take_last(u, np.asarray(flat_idx))
    steps, chains = g_level.shape
    t, c = np.divmod(np.asarray(flat_idx), chains)
    return _stacked_states(u, t, c)


@jit
def _stacked_states(u, t, c):
    """The states ``u[t_i, :, c_i]`` of stacked states ``u`` (steps, dim, chains), as
    columns (dim, len(t)): one compiled program, not op by op."""
    return jnp.moveaxis(u, 1, 0)[:, t, c]


def _level(g, key, seeds, g_seeds, b, ns, lam, worst, grad_g=None):
    """Run every seed's chain for ``ns`` states at threshold ``b``: the states (ns, dim,
    chains), their margins (ns, chains), the adapted lambda and the mean acceptance. With
    ``grad_g`` the moves are :func:`guided_move`'s."""
    state, gs = seeds, g_seeds
    states, margins, accepted = [state], [gs], []
    n_state: Any = None if grad_g is None else _evaluate_with_direction(grad_g, state)[1]
    for i in range(1, ns):
        sigma = min(1.0, lam)
        if grad_g is None:
            v = _propose(jax.random.fold_in(key, i), state, sigma)
            gv = _evaluate(g, v)
            ok = gv >= b
        else:
            v, fwd = guided_move(jax.random.fold_in(key, i), state, n_state, sigma)
            gv, n_v = _evaluate_with_direction(grad_g, v)
            log_a = np.asarray(_guided_log_ratio(state, v, fwd, n_v, sigma), np.float64)
            log_u = np.log(np.asarray(jax.random.uniform(jax.random.fold_in(key, 1000 + i),
                                                         gv.shape)))  # fmt: skip
            ok = (gv >= b) & (log_u < log_a)
            n_state = jnp.where(jnp.asarray(ok)[None, :], n_v, n_state)
        worst.see(v, gv)
        state = jnp.where(jnp.asarray(ok)[None, :], v, state)
        gs = np.where(ok, gv, gs)
        a = float(ok.mean())
        accepted.append(a)
        lam = math.exp(math.log(lam) + (a - TARGET_ACCEPTANCE) / math.sqrt(i))
        states.append(state)
        margins.append(gs)
    return jnp.stack(states), np.stack(margins), lam, float(np.mean(accepted))
