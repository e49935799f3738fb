"""The failure mode around the design point: FORM's design point by batched
Hasofer-Lind-Rackwitz-Fiessler iterations on the gradient through whole flights, and the
importance-sampling estimate around it (:mod:`quadjax.analysis.reliability` dispatches to
them for ``form`` and ``is``)."""

from __future__ import annotations

import math
import time

import jax.numpy as jnp
import numpy as np

from quadjax._base.progress import Progress
from quadjax._base.sharding import shard_last
from quadjax.analysis.estimators import Z95
from quadjax.analysis.flight_space import _draws, _g, _g_and_grad, _unflatten, parse_event
from quadjax.loop import disturbance as dist
from quadjax.loop.scenarios import Scenario
from quadjax.params import as_arrays


def is_estimate(failed, log_w, z: float = Z95) -> dict:
    """The importance-sampling estimate of ``mean(failed * w)``: p, its standard error
    (from the same samples), the normal interval (clipped at 0) and the effective sample
    size of the failing samples."""
    failed = np.asarray(failed, bool)
    log_w = np.asarray(log_w, np.float64)
    n, k = len(failed), int(failed.sum())
    if k == 0:  # no failing sample: the proposal missed the failure region, no interval
        return {"p": 0.0, "se": None, "ci_low": 0.0, "ci_high": None, "ess": 0.0,
                "failures": 0}  # fmt: skip
    terms = np.where(failed, np.exp(log_w), 0.0)
    p = float(terms.mean())
    lw = log_w[failed]
    lse = lambda x: float(np.logaddexp.reduce(x))  # noqa: E731
    ess = math.exp(2 * lse(lw) - lse(2 * lw))  # (sum w)^2 / sum w^2, without underflow
    if n < 2:  # one sample has no spread: a point, no interval
        return {"p": p, "se": None, "ci_low": None, "ci_high": None, "ess": ess, "failures": k}
    se = float(terms.std(ddof=1) / math.sqrt(n))
    return {"p": p, "se": se, "ci_low": max(0.0, p - z * se), "ci_high": p + z * se,
            "ess": ess, "failures": k}  # fmt: skip


def hlrf_step(z, g, grad, damping: float = 1.0):
    """One Hasofer-Lind-Rackwitz-Fiessler step (rows: points): to the point of the
    linearised surface g(z) + grad (z' - z) = 0 nearest the origin, damped."""
    nrm2 = jnp.maximum(jnp.sum(grad**2, axis=0), 1e-30)
    target = ((jnp.sum(grad * z, axis=0) - g) / nrm2) * grad
    return z + damping * (target - z)


def design_point(sc: Scenario, spec, progress: bool = False) -> dict:
    """FORM's design point by batched HL-RF for ``spec`` (a
    :class:`~quadjax.analysis.reliability.FailureSpec`): ``{"z": (n,), "beta", "g", "flights",
    "history"}``. Starts: the origin, and the sweep's first flights scaled to norm 3."""
    params = as_arrays(sc.params)
    cfg = sc.config.replace(record_every=0)
    event = parse_event(spec.event)
    k = spec.form_starts
    template = dist.zeros(params, cfg, (k,))
    spreads = jnp.asarray(spec.spreads, template.factors.dtype)
    _, z_rand = _draws(sc, spec, 0, k, params, cfg)
    z = z_rand * (3.0 / jnp.linalg.norm(z_rand, axis=0))
    z = z.at[:, 0].set(0.0)
    z = shard_last(z)
    static = {"ref_fn": sc.ref_fn, "config": cfg, "event": event}
    best, history = None, []
    bar = Progress(spec.form_iterations, progress, unit="iteration")
    for it in range(spec.form_iterations):
        (_, (g, failed, _)), grad = _g_and_grad(z, params, template, spreads, **static)
        beta = np.asarray(jnp.linalg.norm(z, axis=0))
        gn = np.asarray(g)
        # the nearest point on or past the surface so far
        for j in np.flatnonzero(gn >= 0):
            if best is None or beta[j] < best["beta"]:
                best = {"z": np.asarray(z[:, j]), "beta": float(beta[j]), "g": float(gn[j])}
        history.append({"iteration": it, "beta": beta.tolist(), "g": gn.tolist()})
        bar.update(1, text=f"beta {best['beta']:.3f}" if best else "")
        z = hlrf_step(z, g, grad, damping=0.5 if it else 1.0)
    bar.close()
    if best is None:  # no start reached the surface: take the one nearest to it
        j = int(np.argmax(gn))
        best = {"z": np.asarray(z[:, j]), "beta": float(beta[j]), "g": float(gn[j])}
    return {**best, "flights": k * spec.form_iterations, "history": history}


def around_design_point(sc: Scenario, spec, base: dict, t0: float, progress: bool,
                        chunk: int) -> dict:  # fmt: skip
    """``form`` and ``is`` of a :class:`~quadjax.analysis.reliability.FailureSpec`: the
    design point, then Phi(-beta) or the importance-sampling estimate around it, as the
    fields of a :class:`~quadjax.analysis.reliability.FailureProbability`."""
    event = parse_event(spec.event)
    dp = design_point(sc, spec, progress=progress)
    base.update(beta=dp["beta"], design_g=dp["g"], design_flights=dp["flights"],
                design_converged=dp["g"] >= 0)  # fmt: skip
    if spec.method == "form":
        p = 0.5 * math.erfc(dp["beta"] / math.sqrt(2))
        return {**base, "p": p, "ci_low": None, "ci_high": None, "flights": dp["flights"],
                "wall_s": time.perf_counter() - t0, "design_point": dp}  # fmt: skip
    # importance sampling around the design point, on the sweep's own draws
    params = as_arrays(sc.params)
    cfg = sc.config.replace(record_every=0)
    spreads = jnp.asarray(spec.spreads, jnp.result_type(float))
    shift = jnp.asarray(dp["z"])
    failed_all, log_w_all = [], []
    bar = Progress(spec.flights, progress, unit="flight")
    for start in range(0, spec.flights, chunk):
        n = min(chunk, spec.flights - start)
        d, z = _draws(sc, spec, start, chunk, params, cfg)
        x = shard_last(z + shift[:, None])
        _, failed = _g(params, _unflatten(x, d, spreads), ref_fn=sc.ref_fn, config=cfg,
                       event=event)  # fmt: skip
        log_w = -(shift @ z) - 0.5 * jnp.sum(shift**2)
        failed_all.append(np.asarray(failed)[:n])
        log_w_all.append(np.asarray(log_w, np.float64)[:n])
        bar.update(n)
    bar.close()
    failed, log_w = np.concatenate(failed_all), np.concatenate(log_w_all)
    est = is_estimate(failed, log_w)
    return {**base, **est, "flights": spec.flights + dp["flights"],
            "wall_s": time.perf_counter() - t0, "design_point": dp,
            "trace": {"failed": failed, "log_w": log_w}}  # fmt: skip
