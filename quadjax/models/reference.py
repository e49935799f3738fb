r"""Reference trajectories: the paper's circle (scenario 1) and spiral (scenario 3), hover,
waypoints joined by a clamped cubic spline, and any user function of time.

A reference is a function ``fn(t, params) -> (x, y, z, psi)`` (4,), with ``params`` a
pytree of arrays (traced: changing them never recompiles). Its rates come from the
function itself through :func:`jax.jvp`, not by hand.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class CircleParams(NamedTuple):
    """Scenario 1: x = x0 - ax sin(w t + pi/2), y = -ay sin(w t + pi), z = z0 - az sin(w t + pi/2),
    psi = psi_amp sin(w t + pi)."""

    x0: float = 1.0
    ax: float = 1.0
    ay: float = 2.0
    z0: float = 5.0
    az: float = 3.0
    psi_amp: float = 0.43
    omega: float = math.pi / 30


def circle(t, p: CircleParams):
    ph = p.omega * t
    return jnp.stack(
        [
            p.x0 - p.ax * jnp.sin(ph + math.pi / 2),
            -p.ay * jnp.sin(ph + math.pi),
            p.z0 - p.az * jnp.sin(ph + math.pi / 2),
            p.psi_amp * jnp.sin(ph + math.pi),
        ]
    )


class SpiralParams(NamedTuple):
    """Scenario 3: x = r cos(w t), y = r sin(w t), z = z0 + climb t, psi = psi0.

    Decision (docs/modelling.md §6): the extracted text shows sin for both x and y (a line); we use cos
    for x, which is the spiral the paper's Fig. 18 shows.
    """

    radius: float = 0.5
    omega: float = 0.5
    z0: float = 1.0
    climb: float = 0.1
    psi0: float = math.pi / 3


def spiral(t, p: SpiralParams):
    ph = p.omega * t
    return jnp.stack(
        [p.radius * jnp.cos(ph), p.radius * jnp.sin(ph), p.z0 + p.climb * t, p.psi0 + 0.0 * t]
    )


class HoverParams(NamedTuple):
    x: float = 0.0
    y: float = 0.0
    z: float = 1.0
    psi: float = 0.0


def hover(t, p: HoverParams):
    return jnp.stack([p.x, p.y, p.z, p.psi]) + 0.0 * t


class WaypointParams(NamedTuple):
    """Waypoints ``points`` (n, 4) of (x, y, z, psi) at ``times`` (n,) [s, m, rad], with the
    spline's second derivatives at them, ``moments`` (n, 4) (:func:`waypoint_params`)."""

    times: jax.Array
    points: jax.Array
    moments: jax.Array


def waypoint_params(times, points) -> WaypointParams:
    """The clamped cubic spline through ``points`` (n, 3 or 4: x, y, z[, psi]) at
    increasing ``times`` (n,), n >= 2: it passes through every point at its time, has
    continuous position, velocity and acceleration (C2), and starts and ends at rest (zero
    velocity). Differentiable in ``times`` and ``points``: the moments come from one linear
    solve (:func:`jax.numpy.linalg.solve`), so a notebook can optimise a path through whole
    flights. docs/modelling.md §6 argues the choice."""
    t = jnp.asarray(times)
    y = jnp.asarray(points)
    if y.shape[-1] == 3:
        y = jnp.concatenate([y, jnp.zeros_like(y[:, :1])], axis=1)
    h = jnp.diff(t)
    n = t.shape[0]
    slope = jnp.diff(y, axis=0) / h[:, None]
    # A M = r, the clamped end conditions (zero velocity) in the first and last rows
    diag = jnp.concatenate([2 * h[:1], 2 * (h[:-1] + h[1:]), 2 * h[-1:]])
    a = jnp.diag(diag) + jnp.diag(h, 1) + jnp.diag(h, -1)
    zero = jnp.zeros_like(slope[:1])
    r = 6 * (jnp.concatenate([slope, zero]) - jnp.concatenate([zero, slope]))
    moments = jnp.linalg.solve(a, r) if n > 1 else jnp.zeros_like(y)
    return WaypointParams(t, y, moments)


def waypoints(t, p: WaypointParams):
    """The spline of :func:`waypoint_params` at ``t``; before the first time and after the
    last it holds the end point (where the spline is at rest)."""
    ts, y, m = p.times, p.points, p.moments
    tc = jnp.clip(t, ts[0], ts[-1])
    i = jnp.clip(jnp.searchsorted(ts, tc, side="right") - 1, 0, ts.shape[0] - 2)
    t0, t1 = ts[i], ts[i + 1]
    h = t1 - t0
    a, b = t1 - tc, tc - t0
    return (
        (m[i] * a**3 + m[i + 1] * b**3) / (6 * h)
        + (y[i] / h - m[i] * h / 6) * a
        + (y[i + 1] / h - m[i + 1] * h / 6) * b
    )


def evaluate(fn, t, params):
    """Reference (x, y, z, psi) and its time derivative at ``t``, both (4,)."""
    return jax.jvp(lambda s: fn(s, params), (t,), (jnp.ones_like(t),))


def acceleration(fn, t, params):
    """The reference's second time derivative at ``t`` (4,) (a jvp of :func:`evaluate`'s
    rate; unused, it costs nothing: XLA drops it)."""
    return jax.jvp(lambda s: evaluate(fn, s, params)[1], (t,), (jnp.ones_like(t),))[1]
