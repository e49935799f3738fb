r"""Cascaded PID: position PID to attitude PID plus thrust, the controller most users fly
(Mellinger, Michael and Kumar's near-hover controller, IJRR 2012, Sec. 4; the cascaded PID
of the PX4 and Crazyflie stacks; gym-pybullet-drones' ``DSLPIDControl``).

Position loops (z, x, y), with the observer's estimates (velocities are not measured),
:math:`e = x_{1d} - \hat x_1`, :math:`\dot e = \dot x_{1d} - \hat x_2` and the integral
:math:`I` of :math:`e`:

.. math::
    a = k_p e + k_i I + k_d \dot e,\qquad
    u_4 = m\,\frac{g + a_z}{\cos\hat\phi\cos\hat\theta},\qquad (u_5, u_6) = (a_x, a_y),

with :math:`(u_5, u_6)` turned into :math:`(\phi_d, \theta_d)` by the paper's Eq 18 and
the command filter (as for the AFBC). Attitude loops (phi, theta, psi) command angular
accelerations the same way, scaled by the nominal inertia to torques,
:math:`u_{1,2} = I_{x,y}\,a/l`, :math:`u_3 = I_z b\,a/d`.

Anti-windup: the integrator is clamped, :math:`|I| \le I_{max}` per channel, and it
stops integrating (conditional integration) while a clamped state would grow further.
Both are continuous in the gains (gradients flow; the clamp's gradient is zero while it
holds). Defaults: attitude loops at 15 rad/s in roll and pitch and 8 rad/s in yaw, position
loops at 4 rad/s (about the paper's AFBC position loops), critically damped, a small
position integrator and none on the attitude.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.layout import zeros
from quadjax._base.vecmath import cos
from quadjax.models import plant
from quadjax.models.controllers.base import ControlInputs, Controller
from quadjax.models.controllers.common import (
    FilterState,
    attitude_reference,
    eq18_outputs,
    filter_init,
)
from quadjax.params import OBSERVER_K1, OBSERVER_K2, Params, SimConfig, readonly


class PIDGains(NamedTuple):
    """Each an array of 6 in subsystem order (phi, theta, psi, z, x, y)."""

    kp: np.ndarray = readonly(225.0, 225.0, 64.0, 16.0, 16.0, 16.0)  # [1/s^2]
    ki: np.ndarray = readonly(0.0, 0.0, 0.0, 4.0, 4.0, 4.0)  # [1/s^3]
    kd: np.ndarray = readonly(30.0, 30.0, 16.0, 8.0, 8.0, 8.0)  # [1/s]
    i_max: np.ndarray = readonly(0.1, 0.1, 0.1, 1.0, 1.0, 1.0)  # integrator clamp [rad s, m s]
    k1: np.ndarray = OBSERVER_K1  # observer gain
    k2: np.ndarray = OBSERVER_K2  # observer gain


class State(NamedTuple):
    integral: jax.Array  # (6, *batch) integrated error, subsystem order
    filt: FilterState


def init(dtype=None, batch_shape=()) -> State:
    return State(zeros((6,), batch_shape, dtype), filter_init(dtype, batch_shape))


def step(state: State, inputs: ControlInputs, params: Params, config: SimConfig):
    g, p, dt = params.gains, params.nominal, config.dt
    x1hat, x2hat = inputs.x1hat, inputs.x2hat
    e_pos = inputs.pos_d - x1hat[3:]
    a_pos = (
        g.kp[3:] * e_pos + g.ki[3:] * state.integral[3:] + g.kd[3:] * (inputs.pos_d_dot - x2hat[3:])
    )
    u4 = p.m * (p.g + a_pos[0]) / (cos(x1hat[0]) * cos(x1hat[1]))
    u5, u6 = a_pos[1], a_pos[2]
    filt, ref = attitude_reference(state.filt, u5, u6, inputs, params, config)
    e_att = ref.att - x1hat[:3]
    e_att_dot = ref.rate - x2hat[:3]
    a_att = g.kp[:3] * e_att + g.ki[:3] * state.integral[:3] + g.kd[:3] * e_att_dot
    c = plant.coefficients(p)
    u_att = a_att / jnp.stack([c.b1, c.b2, c.b3])

    e = jnp.concatenate([e_att, e_pos])
    # anti-windup: no integration while clamped and growing; then clamp
    winding = (jnp.abs(state.integral) >= g.i_max) & (state.integral * e > 0)
    integral = jnp.clip(state.integral + jnp.where(winding, 0.0, dt * e), -g.i_max, g.i_max)
    return State(integral, filt), eq18_outputs(u_att, u4, u5, u6, ref)


def loop_polynomial(g):
    """The PD loop e'' + kd e' + kp e = 0 per channel: (a1, a0) = (kd, kp)."""
    return g.kd, g.kp


CONTROLLER = Controller(
    name="pid",
    gains=PIDGains,
    init=init,
    step=step,
    positive=("kp", "kd", "k1", "k2"),
    nonnegative=("ki", "i_max"),
    tunable=("kp", "ki", "kd", "k1", "k2"),  # the loop with the observer it must stay slower than
    doc="cascaded PID (position to attitude plus thrust) with a clamped integrator",
    loop_polynomial=loop_polynomial,
)
