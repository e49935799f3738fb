r"""Quadrotor plant (paper Eqs 5-7, docs/modelling.md §1): mixing, rotor saturation, six channels, integrators.

Inputs from rotor forces :math:`F_j = b\,\omega_j^2`:

.. math::
    u_1 = F_3 - F_1,\quad u_2 = F_4 - F_2,\quad u_3 = F_1 - F_2 + F_3 - F_4,\quad
    u_4 = F_1 + F_2 + F_3 + F_4.

Dynamics, with :math:`W = \omega_1 - \omega_2 + \omega_3 - \omega_4` and gust :math:`w`:

.. math::
    \ddot\phi = \dot\theta\dot\psi a_1 + \dot\theta a_2 W + b_1 u_1 + w_1 \\
    \ddot\theta = \dot\phi\dot\psi a_3 + \dot\phi a_4 W + b_2 u_2 + w_2 \\
    \ddot\psi = \dot\phi\dot\theta a_5 + b_3 u_3 + w_3 \\
    \ddot z = -g + C_\phi C_\theta u_4/m + w_4 \\
    \ddot x = (u_4/m)(C_\phi S_\theta C_\psi + S_\phi S_\psi) + w_5 \\
    \ddot y = (u_4/m)(C_\phi S_\theta S_\psi - S_\phi C_\psi) + w_6

Decision (docs/modelling.md §1): the commanded forces are saturated to :math:`[0, F_{max}]` and the
realised :math:`u_1..u_4` are recomputed from them; plant and observer both see them.

Layout (:mod:`quadjax._base.layout`): components first, batch last; a pose is ``(6, *batch)``, a
force vector ``(4, *batch)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from quadjax._base.numerics import sum0
from quadjax._base.vecmath import sincos
from quadjax.params import Integrator, PhysParams, Saturation, SimConfig

_SPEED_EPS = 1e-9  # [N]: below this a rotor counts as stopped (safe sqrt)


class PlantState(NamedTuple):
    x1: jax.Array  # (6, *batch) pose (phi, theta, psi, z, x, y) [rad, m]
    x2: jax.Array  # (6, *batch) its rate [rad/s, m/s]


def mixing(forces: jax.Array) -> jax.Array:
    """Rotor forces (4, *batch) [N] to inputs (u1, u2, u3, u4) (4, *batch) [N]."""
    f1, f2, f3, f4 = forces[0], forces[1], forces[2], forces[3]
    return jnp.stack([f3 - f1, f4 - f2, f1 - f2 + f3 - f4, f1 + f2 + f3 + f4])


def inverse_mixing(u: jax.Array) -> jax.Array:
    """Inputs (u1, u2, u3, u4) (4, *batch) to rotor forces (4, *batch) [N]."""
    u1, u2, u3, u4 = u[0], u[1], u[2], u[3]
    return 0.25 * jnp.stack(
        [u4 + u3 - 2 * u1, u4 - u3 - 2 * u2, u4 + u3 + 2 * u1, u4 - u3 + 2 * u2]
    )


def saturate(forces, f_max, mode: Saturation = Saturation.HARD, sharpness: float = 20.0):
    r"""Clip rotor forces to :math:`[0, F_{max}]`.

    ``SMOOTH`` is :math:`\mathrm{sp}(kF)/k - \mathrm{sp}(k(F - F_{max}))/k` with the
    softplus :math:`\mathrm{sp}`: infinitely differentiable, within :math:`\ln 2/k` of the
    hard clip, and with a non-zero gradient everywhere (used for gain tuning).
    """
    if Saturation(mode) is Saturation.HARD:
        return jnp.clip(forces, 0.0, f_max)
    k = sharpness
    return (jax.nn.softplus(k * forces) - jax.nn.softplus(k * (forces - f_max))) / k


def rotor_speeds(forces, b):
    """Rotor speeds |w_j| = sqrt(F_j / b) [rad/s], with a gradient that is finite at F_j = 0.

    Double-where idiom: below ``_SPEED_EPS`` the speed is 0 and so is its derivative, instead
    of the infinite derivative of sqrt at 0 (docs/modelling.md §1).
    """
    on = forces > _SPEED_EPS
    safe = jnp.where(on, forces, 1.0)
    return jnp.where(on, jnp.sqrt(safe / b), 0.0)


def rotor_power(speeds, d):
    """Rotor power P = sum_j tau_j w_j = d sum_j w_j^3 [W] (docs/modelling.md §5)."""
    return d * sum0(speeds**3)


def gyro_speed(speeds):
    """W = w1 - w2 + w3 - w4 [rad/s]."""
    return speeds[0] - speeds[1] + speeds[2] - speeds[3]


class Coefficients(NamedTuple):
    """The model's coefficients (paper Eq 6): inertial couplings a1..a5, input gains b1..b3."""

    a1: Any
    a2: Any
    a3: Any
    a4: Any
    a5: Any
    b1: Any
    b2: Any
    b3: Any


def coefficients(p: PhysParams) -> Coefficients:
    return Coefficients(
        (p.iy - p.iz) / p.ix, p.ir / p.ix, (p.iz - p.ix) / p.iy, -p.ir / p.iy,
        (p.ix - p.iy) / p.iz, p.l / p.ix, p.l / p.iy, p.d / (p.b * p.iz),
    )  # fmt: skip


def acceleration(x1, x2, u, gyro, p: PhysParams, w=None):
    """Second derivative of the pose (6, *batch) for pose ``x1``, rate ``x2`` (6, *batch),
    inputs ``u`` (4, *batch) and parameters ``p`` (scalars or ``batch``-shaped)."""
    dphi, dtheta, dpsi = x2[0], x2[1], x2[2]
    a1, a2, a3, a4, a5, b1, b2, b3 = coefficients(p)
    (sphi, sth, spsi), (cphi, cth, cpsi) = sincos(x1[:3])  # one reduction for the three
    thrust = u[3] / p.m
    rows = [
        dtheta * dpsi * a1 + dtheta * a2 * gyro + b1 * u[0],
        dphi * dpsi * a3 + dphi * a4 * gyro + b2 * u[1],
        dphi * dtheta * a5 + b3 * u[2],
        -p.g + cphi * cth * thrust,
        thrust * (cphi * sth * cpsi + sphi * spsi),
        thrust * (cphi * sth * spsi - sphi * cpsi),
    ]
    # the disturbance added row by row, before the stack: the same sums as ``stack + w``,
    # and one row selection in the loop XLA fuses them into, which LLVM then vectorises
    # (a stack added to a concatenation of zeros and gusts ran as scalar code)
    return jnp.stack(rows if w is None else [r + w[i] for i, r in enumerate(rows)])


class PlantInputs(NamedTuple):
    u: jax.Array  # (4, *batch) realised inputs (u1..u4) after saturation [N]
    gyro: jax.Array  # batch: gyroscopic rotor speed W [rad/s]
    w_acc: jax.Array  # (6, *batch) disturbance added to the accelerations (acceleration coupling)
    v_gust: (
        jax.Array
    )  # (6, *batch) gust added to the pose rate (kinematic coupling); zeros if unused


def step(state: PlantState, inputs: PlantInputs, p: PhysParams, config: SimConfig):
    """Advance the plant one step of ``config.dt`` with inputs held (zero-order hold), by
    ``config.integrator``. Returns ``(next_state, y)`` with ``y`` the measured pose at t_k."""
    dt = config.dt

    def deriv(x1, x2):
        return x2 + inputs.v_gust, acceleration(x1, x2, inputs.u, inputs.gyro, p, inputs.w_acc)

    x1, x2 = state
    if Integrator(config.integrator) is Integrator.EULER:
        d1, d2 = deriv(x1, x2)
        return PlantState(x1 + dt * d1, x2 + dt * d2), x1
    k1 = deriv(x1, x2)
    k2 = deriv(x1 + 0.5 * dt * k1[0], x2 + 0.5 * dt * k1[1])
    k3 = deriv(x1 + 0.5 * dt * k2[0], x2 + 0.5 * dt * k2[1])
    k4 = deriv(x1 + dt * k3[0], x2 + dt * k3[1])
    nxt = PlantState(
        x1 + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
        x2 + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]),
    )
    return nxt, x1


def lag_forces(previous, commanded, tau, dt):
    r"""First-order rotor lag :math:`\tau\dot F = F_{cmd} - F`, discretised exactly for a
    command held over the step: :math:`F_k = F_{k-1} + (1 - e^{-dt/\tau})(F_{cmd,k} -
    F_{k-1})`. Resolution: step k's realised force is the filter's value after step k's
    command (so ``tau -> 0`` gives the unlagged loop exactly, not a one-step delay); it stays
    in ``[0, F_max]`` when the commands do (a convex combination)."""
    return previous + (1.0 - jnp.exp(-dt / tau)) * (commanded - previous)


def hover_forces(p: PhysParams):
    """Rotor forces (4, *batch) that hold a level hover: m g / 4 each."""
    h = jnp.asarray(p.m * p.g / 4)
    return jnp.stack([h, h, h, h])
