r"""Pieces every controller of this plant shares: the virtual control (paper Eq 18) and the
command filter that gives the attitude loops the rate of (phi_d, theta_d) (docs/modelling.md §2).

Eq 18 turns the x and y loops' virtual accelerations into a desired roll and pitch, with
the yaw estimate :math:`\hat\psi`:

.. math::
    \theta_d = \arctan\frac{u_5\cos\psi + u_6\sin\psi}{g},\qquad
    \phi_d = \arctan\Big(\cos\theta_d\,\frac{u_5\sin\psi - u_6\cos\psi}{g}\Big).

Command filter (decision, docs/modelling.md §2): :math:`\ddot r = \omega_n^2(r_d - r) - 2\zeta\omega_n\dot r`
per angle, from rest (:math:`r(0) = \dot r(0) = 0`), Euler at dt; its :math:`(r, \dot r,
\ddot r)` are the attitude loops' reference, rate and acceleration. Option
(``RefDerivative.BACKWARD``): :math:`r = r_d`, :math:`\dot r` its backward difference (zero at
the first step), :math:`\ddot r = 0`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax._base.layout import zeros
from quadjax._base.vecmath import arctan, sincos
from quadjax.models.controllers.base import ControlOutputs
from quadjax.params import RefDerivative, SimConfig


def virtual_control(u5, u6, psi, gravity):
    """Eq 18: desired (phi_d, theta_d) from the virtual x, y inputs and the yaw estimate."""
    s_psi, c_psi = sincos(psi)
    tan_theta = (u5 * c_psi + u6 * s_psi) / gravity
    # cos(theta_d) = 1 / sqrt(1 + tan^2 theta_d): both angles from one arctangent of a pair
    tan_phi = (u5 * s_psi - u6 * c_psi) / (gravity * jnp.sqrt(1.0 + tan_theta * tan_theta))
    theta_d, phi_d = arctan(jnp.stack([tan_theta, tan_phi]))
    return phi_d, theta_d


class FilterState(NamedTuple):
    r: jax.Array  # (2,) command-filter output for (phi_d, theta_d) [rad]
    r_dot: jax.Array  # (2,) its rate [rad/s]
    rd_prev: jax.Array  # (2,) previous (phi_d, theta_d), for the backward difference


def filter_init(dtype=None, batch_shape=()) -> FilterState:
    z2 = zeros((2,), batch_shape, dtype)
    return FilterState(z2, z2, z2)


def command_filter(state: FilterState, rd, first_step, config: SimConfig):
    """``(next_state, r, r_dot, r_ddot)`` for the raw desired angles ``rd`` (2, *batch)."""
    dt = config.dt
    if RefDerivative(config.ref_derivative) is RefDerivative.FILTER:
        wn, zeta = config.filter_wn, config.filter_zeta
        r, r_dot = state.r, state.r_dot
        r_ddot = wn**2 * (rd - r) - 2 * zeta * wn * r_dot
        return FilterState(r + dt * r_dot, r_dot + dt * r_ddot, rd), r, r_dot, r_ddot
    r_dot = jnp.where(first_step, 0.0, (rd - state.rd_prev) / dt)
    return FilterState(rd, r_dot, rd), rd, r_dot, jnp.zeros_like(rd)


class AttitudeReference(NamedTuple):
    """What the attitude loops track, from the position loops' (u5, u6)."""

    att: jax.Array  # (3,) filtered (phi_d, theta_d) and psi_d [rad]
    rate: jax.Array  # (3,) their rates [rad/s]
    accel: jax.Array  # (3,) their accelerations [rad/s^2]
    raw: jax.Array  # (3,) Eq 18's (phi_d, theta_d) before the filter, and psi_d [rad]


def eq18_outputs(u_att, u4, u5, u6, ref: AttitudeReference) -> ControlOutputs:
    """The outputs of an Eq-18 controller: ``u = (u1, u2, u3, u4)`` from the attitude
    loops' ``u_att`` (3, *batch) and the thrust ``u4``; the observer's x, y input
    ``(u5, u6)``; Eq 18's desired attitude."""
    return ControlOutputs(jnp.stack([u_att[0], u_att[1], u_att[2], u4]), jnp.stack([u5, u6]),
                          ref.raw)  # fmt: skip


def attitude_reference(filt: FilterState, u5, u6, inputs, params, config: SimConfig):
    """Eq 18 on the yaw estimate, then the command filter: ``(next_filter_state,
    AttitudeReference)``. ``inputs`` is the step's :class:`~quadjax.models.controllers.base.ControlInputs`."""
    phi_d, theta_d = virtual_control(u5, u6, inputs.x1hat[2], params.nominal.g)
    filt, r, r_dot, r_ddot = command_filter(
        filt, jnp.stack([phi_d, theta_d]), inputs.first_step, config
    )
    ref = AttitudeReference(
        jnp.concatenate([r, inputs.psi_d[None]]),
        jnp.concatenate([r_dot, inputs.psi_d_dot[None]]),
        jnp.concatenate([r_ddot, inputs.psi_d_ddot[None]]),
        jnp.stack([phi_d, theta_d, inputs.psi_d]),
    )
    return filt, ref


def backstepping_polynomial(g):
    """The backstepping error system z1' = -c1 z1 + z2, z2' = -z1 - c2 z2 per channel: the
    coefficients (a1, a0) of s^2 + (c1 + c2) s + c1 c2 + 1 (the AFBC's and the plain
    backstepping's ``loop_polynomial``)."""
    return g.c1 + g.c2, g.c1 * g.c2 + 1.0
