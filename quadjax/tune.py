r"""Gain tuning by gradient descent through whole flights (optax).

The tuned gains (default ``c1, c2, gamma``, each an array of 6) are kept positive by a log
parametrisation, :math:`g = e^{\lambda}`. Each optimisation step draws a fresh batch of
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
pitch cost more before they flip, which with the paper's gains one in three draws of a
+-40 % inertia does; without it the tuned gains still lost about one flight in 600),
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
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from quadjax.params import GAIN_NAMES, Gains, ObserverXY, Saturation, as_arrays
from quadjax.scenarios import Scenario
from quadjax.simulate import rollout
from quadjax.sweep import METRIC_COLUMNS, perturb, run_sweep, sample_factors, trajectory_keys

_TRAIN_STREAM = 0x5EED  # training and validation draw from streams a sweep never uses
_VAL_STREAM = 0x7A11


class LossWeights(NamedTuple):
    effort: float = 1e-3  # [1/(N^2 s)]
    energy: float = 1e-3  # [1/J]
    tilt: float = 0.3  # [1/(rad^2 s)]


def _stream_seed(base_seed: int, stream: int) -> int:
    return (base_seed * 1_000_003 + stream) % (2**31 - 1)


@dataclasses.dataclass
class TuneResult:
    gains: Gains  # best gains by validation
    history: list  # one dict per optimisation step
    best_step: int
    compile_s: float
    step_s: float  # mean seconds per optimisation step after the first


def flight_cost(log_gains: dict, base: Gains, params, gust_key, factors, ref_fn, config, weights):
    """One trajectory's cost J_i and its divergence flag, differentiable in ``log_gains``."""
    gains = base._replace(**{k: jnp.exp(v) for k, v in log_gains.items()})
    p = perturb(params._replace(gains=gains), factors)
    _, _, m = rollout(p, gust_key, ref_fn, config, remat=True)
    cost = (
        m.tracking_cost
        + weights.effort * m.effort
        + weights.energy * m.energy
        + weights.tilt * m.tilt_cost
    )
    return cost, m.diverged


def flight_costs(log_gains, base, params, gust_keys, factors, ref_fn, config, weights):
    """Per-trajectory costs (batch,) (the divergence flags dropped)."""
    one = lambda k, f: flight_cost(log_gains, base, params, k, f, ref_fn, config, weights)[0]  # noqa: E731
    return jax.vmap(one)(gust_keys, factors)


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
def _train_step(log_gains, opt_state, base, params, gust_keys, factors, ref_fn, config,
                weights, cvar, opt):  # fmt: skip
    """One adam step. Gradients are taken per trajectory and a trajectory that diverged (or
    whose gradient is not finite) is left out by selection, not by multiplication, so its
    NaN cannot leak into the others."""

    def one(k, f):
        return jax.value_and_grad(flight_cost, has_aux=True)(
            log_gains, base, params, k, f, ref_fn, config, weights
        )

    (costs, diverged), grads = jax.vmap(one)(gust_keys, factors)
    finite = jax.vmap(
        lambda g: jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(g)])
        )
    )(grads)
    usable = ~diverged & finite & jnp.isfinite(costs)
    w = aggregate_weights(costs, usable, cvar)
    grad = jax.tree_util.tree_map(
        lambda g: jnp.tensordot(
            w, jnp.where(usable.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0), axes=1
        ),
        grads,
    )
    loss = jnp.sum(w * jnp.where(usable, costs, 0.0))
    updates, opt_state = opt.update(grad, opt_state, log_gains)
    return (optax.apply_updates(log_gains, updates), opt_state, loss, _norm(grad),
            jnp.sum(diverged))  # fmt: skip


def validation_score(table_summary: dict, energy_ref: float | None) -> float:
    """Mean position rms (sqrt(rms_x^2 + rms_y^2 + rms_z^2) averaged over the healthy flights
    of the set) plus 10 times the diverged fraction (one lost flight in 32 costs 0.31 m) and
    10 per unit of mean-energy rise beyond 10 % of the paper gains'."""
    rows, _ = table_summary
    col = {c: i for i, c in enumerate(METRIC_COLUMNS)}
    ok = rows[:, col["diverged"]] < 0.5
    pos = np.sqrt(
        rows[ok][:, col["rms_x"]] ** 2
        + rows[ok][:, col["rms_y"]] ** 2
        + rows[ok][:, col["rms_z"]] ** 2
    )
    score = float(pos.mean()) if ok.any() else 1e3
    score += 10.0 * float((~ok).mean())
    if energy_ref and ok.any():
        score += 10.0 * max(0.0, float(rows[ok][:, col["energy_j"]].mean()) / energy_ref - 1.10)
    return score


def _row(step, loss, val, gnorm, gains, names) -> dict:
    row = {"step": step, "train_loss": loss, "val_loss": val, "grad_norm": gnorm}
    for n in names:
        for sub, v in zip(("phi", "theta", "psi", "z", "x", "y"), getattr(gains, n), strict=True):
            row[f"{n}_{sub}"] = float(v)
    return row


def loss_figure(history):
    """Training and validation loss against the optimisation step."""
    from quadjax.plotting import plt

    fig, ax = plt.subplots(figsize=(7, 4))
    tr = [(r["step"], r["train_loss"]) for r in history if r["train_loss"] is not None]
    va = [(r["step"], r["val_loss"]) for r in history if r["val_loss"] is not None]
    if tr:
        ax.plot(*zip(*tr, strict=True), "b.-", label="training loss (batch mean)")
    ax2 = ax.twinx()
    if va:
        ax2.plot(*zip(*va, strict=True), "ro-", label="validation score (mean position rms [m])")
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("training loss", color="b")
    ax2.set_ylabel("validation score", color="r")
    fig.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_results(out, result: TuneResult, names, sc: Scenario):
    """gains.json, history.csv, summary.json (what ran and the validation scores), loss.png."""
    from quadjax import io

    io.save_gains(out / "gains.json", result.gains)
    scores = [r["val_loss"] for r in result.history if r["val_loss"] is not None]
    io.write_json(
        out / "summary.json",
        {
            "scenario": sc.number,
            "duration": sc.config.duration,
            "observer_xy": ObserverXY(sc.config.observer_xy).value,
            "tuned": list(names),
            "steps": len(result.history) - 1,
            "validation_paper_gains": result.history[0]["val_loss"],
            "validation_best": min(scores) if scores else None,
            "best_step": result.best_step,
            "compile_s": result.compile_s,
            "step_s": result.step_s,
            "jax_version": jax.__version__,
        },
    )
    header = list(result.history[0].keys())
    fmt = lambda v: "" if v is None else (f"{v:.9g}" if isinstance(v, float) else v)  # noqa: E731
    io.write_csv(out / "history.csv", header, [[fmt(r[h]) for h in header] for r in result.history])
    io.save_figure(loss_figure(result.history), out / "loss.png")


def tune(
    sc: Scenario,
    steps: int = 40,
    batch: int = 16,
    base_seed: int = 0,
    names=("c1", "c2", "gamma"),
    lr: float = 0.05,
    inertia_spread: float = 0.4,
    cvar: float | None = None,
    val_every: int = 5,
    val_count: int = 64,
    weights: LossWeights | None = None,
    progress: bool = False,
) -> TuneResult:
    """Tune ``names`` of ``sc``'s gains; see the module docstring for the loss."""
    from quadjax.validation import ValidationError, check_count, check_range, check_seed

    weights = LossWeights() if weights is None else weights
    steps, batch = check_count("steps", steps), check_count("batch", batch)
    val_every, val_count = check_count("val_every", val_every), check_count("val_count", val_count)
    base_seed = check_seed(base_seed)
    check_range("lr", lr, 0.0, 10.0, lo_open=True)
    check_range("inertia_spread", inertia_spread, 0.0, 1.0)
    if cvar is not None:
        check_range("cvar", cvar, 0.0, 1.0, lo_open=True, hi_open=False)
    names = tuple(names)
    for n in names:
        if n not in GAIN_NAMES:
            raise ValidationError(
                f"tune = {n!r} is invalid: expected names among {', '.join(GAIN_NAMES)}"
            )

    params = as_arrays(sc.params)
    base = params.gains
    train_cfg = sc.config.replace(record_every=0, saturation=Saturation.SMOOTH)
    opt = optax.chain(optax.zero_nans(), optax.clip_by_global_norm(1.0), optax.adam(lr))
    log_gains = {n: jnp.log(getattr(base, n)) for n in names}
    opt_state = opt.init(log_gains)
    train_seed = _stream_seed(base_seed, _TRAIN_STREAM)
    val_seed = _stream_seed(base_seed, _VAL_STREAM)
    dtype = jnp.result_type(float)

    def current_gains(lg):
        # untuned gains keep the user's values exactly (not their float32 round trip)
        return Gains(
            **{k: np.asarray(getattr(sc.params.gains, k), np.float64) for k in GAIN_NAMES}
        )._replace(**{k: np.exp(np.asarray(v, np.float64)) for k, v in lg.items()})

    def validate(gains):
        r = run_sweep(sc.replace(params=sc.params._replace(gains=gains)), val_count,
                      inertia_spread, base_seed=val_seed, chunk=val_count)  # fmt: skip
        return r["table"], r["summary"]

    paper_val = validate(current_gains(log_gains))
    energy_ref = (
        float(paper_val[1]["metrics"]["energy_j"]["mean"])
        if paper_val[1]["metrics"]["energy_j"]
        else None
    )
    best = (validation_score(paper_val, energy_ref), 0, current_gains(log_gains))
    history, t_steps, compile_s = [_row(0, None, best[0], None, best[2], names)], [], 0.0
    history[0]["train_diverged"] = None
    for step in range(1, steps + 1):
        idx = np.arange((step - 1) * batch, step * batch)
        gk, _ = trajectory_keys(train_seed, idx)
        fac = jnp.asarray(sample_factors(train_seed, idx, inertia_spread), dtype)
        t0 = time.perf_counter()
        log_gains, opt_state, loss, gnorm, n_div = _train_step(
            log_gains, opt_state, base, params, gk, fac, sc.ref_fn, train_cfg, weights, cvar, opt
        )
        loss, gnorm = float(loss), float(gnorm)
        (t_steps if step > 1 else [None]).append(time.perf_counter() - t0)
        if step == 1:
            compile_s = time.perf_counter() - t0
        gains = current_gains(log_gains)
        score = None
        if step % val_every == 0 or step == steps:
            score = validation_score(validate(gains), energy_ref)
            if score < best[0]:
                best = (score, step, gains)
        row = _row(step, loss, score, gnorm, gains, names)
        row["train_diverged"] = int(n_div)
        history.append(row)
        if progress:
            val = f", val {row['val_loss']:.4f}" if row["val_loss"] is not None else ""
            sys.stderr.write(
                f"\r  step {step}/{steps}: train loss {loss:.4f}{val}, |grad| {gnorm:.3g}   "
            )
            sys.stderr.flush()
    if progress:
        sys.stderr.write("\n")
    return TuneResult(
        best[2], history, best[1], compile_s, float(np.mean(t_steps)) if t_steps else float("nan")
    )
