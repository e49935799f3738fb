"""Flights in standard-normal space: a flight's driving normals and factor normals as one
point ``z``, the events and their limit states, and the margin as a batch-last function of
``z`` (:func:`flight_limit_state`), which the rare-event estimators, FORM and importance
sampling evaluate.

The factors map through their CDF, :math:`f = 1 + F (2 \\Phi(z_f) - 1)`, so every flight
of a sweep is a standard-normal point and a failure event the region where
:math:`g(z) \\ge 0`: ``diverged`` is ``flip_index - 1``, ``tilt:DEG`` the max tilt minus
DEG, ``error:M`` the max position error minus M (each or diverged).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from quadjax._base.compiling import jit
from quadjax._base.sharding import shard_last
from quadjax._base.validation import (
    fail,
)
from quadjax.analysis.sampling import draw_disturbance
from quadjax.loop import disturbance as dist
from quadjax.loop.closed_loop import rollout
from quadjax.loop.metrics import Metrics
from quadjax.loop.scenarios import Scenario
from quadjax.params import as_arrays


def parse_event(text: str) -> tuple:
    """``diverged``, ``tilt:DEG`` or ``error:M`` as (kind, threshold)."""
    kind, _, value = str(text).partition(":")
    if kind == "diverged" and not value:
        return "diverged", None
    if kind in ("tilt", "error") and value:
        try:
            x = float(value)
        except ValueError:
            x = float("nan")
        hi = 90.0 if kind == "tilt" else 1e3
        if 0 < x < hi:
            return kind, x
        fail("event", text, f"{kind}:X with X in (0, {hi:g})")
    fail("event", text, "diverged, tilt:DEG or error:M")


def limit_state(m: Metrics, event: tuple):
    """(g, failed) per flight: the smooth limit state and the event's indicator, the same
    event every estimator counts: ``g >= 0`` or diverged. For ``diverged`` that is a flight
    the guard froze, or one whose tilt passed the flip limit at some instant (``flip_index
    >= 1``) and came back within the guard's block of 100 steps."""
    kind, x = event
    if kind == "diverged":
        g = m.flip_index - 1.0
    else:
        g = (m.max_tilt if kind == "tilt" else m.max_pos_err) - x
    return g, m.diverged | (g >= 0)


def margin(m: Metrics, event: tuple):
    """The continuous margin of subset simulation: the limit state, +inf where the flight
    diverged (its tilt or error may be NaN there)."""
    g, _ = limit_state(m, event)
    return jnp.where(m.diverged | jnp.isnan(g), jnp.inf, g)


def _factors(zf, spreads):
    """Standard normals (4, *batch) -> the sweep's uniform factors."""
    return 1.0 + spreads[:, None] * (2.0 * ndtr(zf) - 1.0)


def _unit_factors(fac, spreads):
    """The sweep's factors (4, *batch) -> their standard normals (0 where the spread is 0)."""
    r = jnp.where(spreads[:, None] > 0, (fac - 1.0) / jnp.maximum(spreads[:, None], 1e-30), 0.0)
    return ndtri(jnp.clip((r + 1.0) / 2.0, 1e-7, 1 - 1e-7))


def _flatten(d: dist.Disturbance, zf):
    """The standard-normal point (n, *batch) of a disturbance's normals and factor normals."""
    batch = zf.shape[1:]
    parts = [x.reshape((-1, *batch)) for x in dist.normals(d)] + [zf]
    return jnp.concatenate(parts, axis=0)


def _unflatten(z, template: dist.Disturbance, spreads):
    batch = z.shape[1:]
    out, i = {}, 0
    for name in ("gust_init", "gust", "sensor"):
        leaf = getattr(template, name)
        if leaf is None:
            continue
        core = leaf.shape[: leaf.ndim - len(template.batch_shape)]
        size = int(np.prod(core))
        out[name] = z[i : i + size].reshape(core + batch)
        i += size
    zf = z[i : i + 4]
    return template._replace(**out, factors=_factors(zf, spreads))


@jit
def _one_point(u, one, spreads):
    """The disturbance (batch shape ()) of one standard-normal point ``u`` (n,), ``one`` a
    template of batch (1,): one compiled program (op by op, the factors' map alone compiled
    some fifteen small ones)."""
    return dist.take(_unflatten(u[:, None], one, spreads), 0)


@jit(static_argnames=("ref_fn", "config", "event"))
def _g(params, d, *, ref_fn, config, event):
    _, _, m = rollout(params, d, ref_fn, config)
    return limit_state(m, event)


def _g_of_z(z, params, template, spreads, *, ref_fn, config, event):
    """The limit state's sum (its gradient: every flight's own) and, per flight, the limit
    state, the event's indicator and the margin (+inf where the flight diverged)."""
    _, _, m = rollout(params, _unflatten(z, template, spreads), ref_fn, config, remat=True)
    g, failed = limit_state(m, event)
    return jnp.sum(g), (g, failed, margin(m, event))


_g_and_grad = jit(
    jax.value_and_grad(_g_of_z, has_aux=True), static_argnames=("ref_fn", "config", "event")
)


def _draws(sc, spec, start, count, params, cfg):
    """Flights ``start .. start + count`` of the sweep's distribution: their disturbance
    (batch last) and standard-normal points."""
    idx = np.arange(start, start + count)
    d = draw_disturbance(spec.seed, idx, spec.inertia_spread, spec.mass_spread, params, cfg)
    spreads = jnp.asarray(spec.spreads, d.factors.dtype)
    return d, _flatten(d, _unit_factors(d.factors, spreads))


@jit(static_argnames=("ref_fn", "config", "event"))
def _margin(params, z, template, spreads, *, ref_fn, config, event):
    _, _, m = rollout(params, _unflatten(z, template, spreads), ref_fn, config)
    return margin(m, event)


def flight_limit_state(sc: Scenario, spec, chunk: int):
    """``(g, dim, unflatten, grad_g)``: the flights' margin as a batch-last function of
    standard normals ``u (dim, B)`` (flown ``chunk`` at a time, the last chunk padded, so one
    program serves every batch size), the dimension, the map of one point to its
    :class:`~quadjax.loop.disturbance.Disturbance`, and ``u -> (margins, gradients)``
    through the whole flights (for :func:`quadjax.analysis.estimators.guided_move`)."""
    params = as_arrays(sc.params)
    cfg = sc.config.replace(record_every=0)
    event = parse_event(spec.event)
    template = dist.zeros(params, cfg, (chunk,))
    spreads = jnp.asarray(spec.spreads, template.factors.dtype)
    dim = int(_flatten(template, template.factors).shape[0])
    static = {"ref_fn": sc.ref_fn, "config": cfg, "event": event}

    def chunks(u):  # (z of one chunk, sharded and padded; its flights)
        for s in range(0, u.shape[1], chunk):
            z = u[:, s : s + chunk]
            n = z.shape[1]
            z = jnp.pad(z, ((0, 0), (0, chunk - n))) if n < chunk else z
            yield shard_last(z), n

    def g(u):
        return np.concatenate([np.asarray(_margin(params, z, template, spreads, **static))[:n]
                               for z, n in chunks(u)])  # fmt: skip

    def unflatten(u):
        return _one_point(jnp.asarray(u), dist.zeros(params, cfg, (1,)), spreads)

    def grad_g(u):
        values, grads = [], []
        for z, n in chunks(u):
            (_, (_, _, m)), gz = _g_and_grad(z, params, template, spreads, **static)
            values.append(np.asarray(m)[:n])
            grads.append(gz[:, :n])
        return np.concatenate(values), jnp.concatenate(grads, axis=1)

    return g, dim, unflatten, grad_g
