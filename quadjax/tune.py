r"""Gain tuning by gradient descent through whole flights (optax).

The tuned gains (by default the controller's ``tunable`` ones: the AFBC's ``c1, c2,
gamma``, each an array of 6) are kept positive by a log parametrisation, :math:`g = e^{\lambda}`. Each optimisation step draws a fresh batch of
``batch`` gust seeds and inertia factors (uniform in :math:`[1 - F, 1 + F]`) and
minimises

.. math::
    L = \mathrm{mean}_i\, J_i \quad\text{or}\quad \mathrm{CVaR}_\alpha(J) = \text{mean of the
    worst } \alpha \text{ fraction},\qquad
    J_i = \int_{t_w}^{T} \lVert e_{pos}\rVert^2 + e_\psi^2\,dt
          + w_u \int_0^T \textstyle\sum_j (F_j - mg/4)^2\,dt + w_E\,E
          + w_\theta \int_0^T \phi^2 + \theta^2\,dt,

with :math:`t_w` the metrics window start (``SimConfig.t_transient``, at most half the
flight), :math:`E` the rotor energy [J]. Defaults: ``w_effort = 1e-3`` [1/(N^2 s)] and
``w_energy = 1e-3`` [1/J] (an energy rise of 10 J costs as much as 0.01 m^2 s of tracking),
``w_tilt = 0.3`` [1/(rad^2 s)] (a robustness margin: flights that start to rock in roll and
pitch cost more before they flip; it was chosen when round 1's observer reading flipped
one draw in three of a +-40 % inertia, and is kept as a guard against gains that trade
tilt for tracking),
``lr = 0.05`` on the log-gains (about 5 % per step), adam with global-norm clipping at 1
and NaN gradients zeroed (a flight that diverges is frozen by the divergence guard, but the
backward pass through its last block can be NaN).

The rollout is differentiated with the smooth rotor saturation and ``jax.checkpoint``
around every block of 100 steps, so reverse-mode memory is O(blocks + 100 steps), not
O(steps). A fixed validation set (seeds from a stream training never draws from) is
evaluated every ``val_every`` steps with the sweep machinery (hard saturation, as a sweep
runs); the gains with the best validation score are returned.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from quadjax import layout
from quadjax.controllers import get_controller
from quadjax.params import SUBSYSTEMS, Saturation, as_arrays
from quadjax.progress import Progress
from quadjax.sampling import (
    TRAIN_STREAM,
    VALIDATION_STREAM,
    perturb,
    sample_factors,
    stream_seed,
    trajectory_keys,
)
from quadjax.scenarios import Scenario
from quadjax.simulate import rollout
from quadjax.sweep import COLUMNS, SweepSpec, position_rms, run_sweep
from quadjax.validation import check_count, check_range, check_seed, fail


class LossWeights(NamedTuple):
    effort: float = 1e-3  # [1/(N^2 s)]
    energy: float = 1e-3  # [1/J]
    tilt: float = 0.3  # [1/(rad^2 s)]


@dataclasses.dataclass
class TuneResult:
    gains: NamedTuple  # best gains by validation (the controller's gains pytree)
    names: tuple  # the gains tuned
    history: list  # one dict per optimisation step
    best_step: int
    compile_s: float
    step_s: float  # mean seconds per optimisation step after the first


def flight_costs(log_gains: dict, params, gust_keys, factors, *, ref_fn, config, weights):
    """The costs J_i (B,) and divergence flags (B,) of the batch of flights with gust keys
    ``gust_keys`` (B,) and perturbation ``factors`` (B, 4), differentiable in ``log_gains``
    (the tuned gains' logarithms, shared ``(6,)`` or per flight ``(6, B)``; the others stay
    ``params.gains``). One batch-last rollout (:mod:`quadjax.layout`)."""
    gains = params.gains._replace(**{k: jnp.exp(v) for k, v in log_gains.items()})
    p = perturb(params._replace(gains=gains), factors.T)
    _, _, m = rollout(p, gust_keys, ref_fn, config, remat=True)
    cost = (
        m.tracking_cost
        + weights.effort * m.effort
        + weights.energy * m.energy_j
        + weights.tilt * m.tilt_cost
    )
    return cost, m.diverged


def _norm(tree):
    return jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(tree)))


def aggregate_weights(costs, usable, cvar: float | None):
    """Weights (batch,) that turn per-trajectory costs into the loss: the mean over the
    usable trajectories, or CVaR: the mean of the worst ``cvar`` fraction of them."""
    n = costs.shape[0]
    w = usable.astype(costs.dtype)
    if cvar is not None:
        k = max(1, int(np.ceil(cvar * n)))
        ranked = jnp.where(usable, costs, -jnp.inf)
        threshold = jax.lax.top_k(ranked, k)[0][-1]
        w = w * (ranked >= threshold)
    return w / jnp.maximum(w.sum(), 1.0)


@functools.partial(jax.jit, static_argnames=("ref_fn", "config", "weights", "cvar", "opt"))
def _train_step(log_gains, opt_state, params, gust_keys, factors, *, ref_fn, config, weights,
                cvar, opt):  # fmt: skip
    """One adam step. Gradients are taken per trajectory: the log-gains are given to every
    flight of the batch as its own copy (6, B), so column i of the gradient of sum_i J_i is
    flight i's gradient alone (the flights never mix). A trajectory that diverged (or whose
    gradient is not finite) is left out by selection, not by multiplication, so its NaN
    cannot leak into the others."""
    per_flight = {k: layout.broadcast(v, gust_keys.shape) for k, v in log_gains.items()}

    def total(lg):
        costs, diverged = flight_costs(
            lg, params, gust_keys, factors, ref_fn=ref_fn, config=config, weights=weights
        )
        return jnp.sum(costs), (costs, diverged)

    grads, (costs, diverged) = jax.grad(total, has_aux=True)(per_flight)  # leaves (6, B)
    finite = jnp.stack(
        [jnp.all(jnp.isfinite(g), axis=0) for g in jax.tree_util.tree_leaves(grads)]
    ).all(axis=0)
    usable = ~diverged & finite & jnp.isfinite(costs)
    w = aggregate_weights(costs, usable, cvar)
    grad = jax.tree_util.tree_map(lambda g: jnp.sum(w * jnp.where(usable, g, 0.0), axis=-1), grads)
    loss = jnp.sum(w * jnp.where(usable, costs, 0.0))
    updates, opt_state = opt.update(grad, opt_state, log_gains)
    return (optax.apply_updates(log_gains, updates), opt_state, loss, _norm(grad),
            jnp.sum(diverged))  # fmt: skip


def validation_score(table_summary: dict, energy_ref: float | None) -> float:
    """Mean position rms (sqrt(rms_x^2 + rms_y^2 + rms_z^2) averaged over the healthy flights
    of the set) plus 10 times the diverged fraction (one lost flight in 32 costs 0.31 m) and
    10 per unit of mean-energy rise beyond 10 % of the paper gains'."""
    rows, _ = table_summary
    col = {c: i for i, c in enumerate(COLUMNS)}
    ok = rows[:, col["diverged"]] < 0.5
    pos = position_rms(rows[ok])
    score = float(pos.mean()) if ok.any() else 1e3
    score += 10.0 * float((~ok).mean())
    if energy_ref and ok.any():
        score += 10.0 * max(0.0, float(rows[ok][:, col["energy_j"]].mean()) / energy_ref - 1.10)
    return score


def _row(step, loss, val, gnorm, gains, names) -> dict:
    row = {"step": step, "train_loss": loss, "val_loss": val, "grad_norm": gnorm}
    for n in names:
        values = np.asarray(getattr(gains, n)).reshape(-1)
        labels = SUBSYSTEMS if len(values) == 6 else range(len(values))
        for sub, v in zip(labels, values, strict=True):
            row[f"{n}_{sub}"] = float(v)
    return row


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """What a tuning run does (validated on construction)."""

    steps: int = 30  # optimisation steps
    batch: int = 16  # gust seeds and inertia draws per step
    base_seed: int = 0
    names: tuple | None = None  # the gains tuned (default: the controller's tunable ones)
    lr: float = 0.05  # adam learning rate on the log-gains
    inertia_spread: float = 0.4
    cvar: float | None = None  # minimise the mean of the worst fraction instead of the mean
    val_every: int = 5
    val_count: int = 64
    weights: LossWeights = LossWeights()

    def __post_init__(self):
        for name in ("steps", "batch", "val_every", "val_count"):
            object.__setattr__(self, name, check_count(name, getattr(self, name)))
        object.__setattr__(self, "base_seed", check_seed(self.base_seed))
        object.__setattr__(self, "lr", check_range("lr", self.lr, 0.0, 10.0, lo_open=True))
        object.__setattr__(self, "inertia_spread",
                           check_range("inertia_spread", self.inertia_spread, 0.0, 1.0))  # fmt: skip
        if self.cvar is not None:
            object.__setattr__(self, "cvar", check_range("cvar", self.cvar, 0.0, 1.0,
                                                         lo_open=True, hi_open=False))  # fmt: skip
        if self.names is not None:
            names = (self.names,) if isinstance(self.names, str) else tuple(self.names)
            if not names:
                fail("names", self.names, "at least one gain name")
            object.__setattr__(self, "names", names)


def tune(sc: Scenario, spec: TuneSpec = TuneSpec(), *, progress: bool = False) -> TuneResult:
    """Tune ``names`` of ``sc``'s controller gains; see the module docstring for the loss."""
    if not isinstance(spec, TuneSpec):
        fail("spec", spec, "a quadjax.tune.TuneSpec")
    controller = get_controller(sc.config.controller)
    names = spec.names or controller.tunable
    for n in names:
        if n not in controller.gains._fields:
            fail("names", n, f"gain names of the {controller.name} controller among "
                 f"{', '.join(controller.gains._fields)}")  # fmt: skip

    params = as_arrays(sc.params)
    train_cfg = sc.config.replace(record_every=0, saturation=Saturation.SMOOTH)
    opt = optax.chain(optax.zero_nans(), optax.clip_by_global_norm(1.0), optax.adam(spec.lr))
    log_gains = {n: jnp.log(getattr(params.gains, n)) for n in names}
    opt_state = opt.init(log_gains)
    train_seed = stream_seed(spec.base_seed, TRAIN_STREAM)
    val_seed = stream_seed(spec.base_seed, VALIDATION_STREAM)
    dtype = jnp.result_type(float)
    user_gains = sc.params.gains

    def current_gains(lg):
        # untuned gains keep the user's values exactly (not their float32 round trip)
        exact = {
            k: np.asarray(getattr(user_gains, k), np.float64) for k in controller.gains._fields
        }
        tuned = {k: np.exp(np.asarray(v, np.float64)) for k, v in lg.items()}
        return controller.gains(**{**exact, **tuned})

    def validate(gains):
        val = SweepSpec(spec.val_count, spec.inertia_spread, base_seed=val_seed)
        r = run_sweep(sc.replace(params=sc.params._replace(gains=gains)), val, chunk=spec.val_count)
        return r["table"], r["summary"]

    paper_val = validate(current_gains(log_gains))
    e_stats = paper_val[1]["metrics"]["energy_j"]
    energy_ref = float(e_stats["mean"]) if e_stats else None
    best = (validation_score(paper_val, energy_ref), 0, current_gains(log_gains))
    history, t_steps, compile_s = [_row(0, None, best[0], None, best[2], names)], [], 0.0
    history[0]["train_diverged"] = None
    bar = Progress(spec.steps, progress, unit="step")
    for step in range(1, spec.steps + 1):
        idx = np.arange((step - 1) * spec.batch, step * spec.batch)
        gk, _ = trajectory_keys(train_seed, idx)
        fac = jnp.asarray(sample_factors(train_seed, idx, spec.inertia_spread), dtype)
        t0 = time.perf_counter()
        log_gains, opt_state, loss, gnorm, n_div = _train_step(
            log_gains, opt_state, params, gk, fac, ref_fn=sc.ref_fn, config=train_cfg,
            weights=spec.weights, cvar=spec.cvar, opt=opt,
        )  # fmt: skip
        loss, gnorm = float(loss), float(gnorm)
        (t_steps if step > 1 else [None]).append(time.perf_counter() - t0)
        if step == 1:
            compile_s = time.perf_counter() - t0
        gains = current_gains(log_gains)
        score = None
        if step % spec.val_every == 0 or step == spec.steps:
            score = validation_score(validate(gains), energy_ref)
            if score < best[0]:
                best = (score, step, gains)
        row = _row(step, loss, score, gnorm, gains, names)
        row["train_diverged"] = int(n_div)
        history.append(row)
        val = f", val {score:.4f}" if score is not None else ""
        bar.update(1, text=f": train loss {loss:.4f}{val}, |grad| {gnorm:.3g}")
    bar.close()
    return TuneResult(
        best[2],
        names,
        history,
        best[1],
        compile_s,
        float(np.mean(t_steps)) if t_steps else float("nan"),
    )
