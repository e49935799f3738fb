r"""Classical model-based backstepping: the nominal model's f and g inverted, no fuzzy
approximator and no robust term, the "full knowledge of the dynamics" controller the paper
argues against (Sec. 1; Krstic, Kanellakopoulos and Kokotovic, *Nonlinear and Adaptive
Control Design*, 1995, ch. 2; for quadrotors Bouabdallah and Siegwart, ICRA 2005).

Per subsystem :math:`i`, with the observer's estimates (velocities are not measured):

.. math::
    z_{1} = x_{1d} - \hat x_1,\quad \alpha = \dot x_{1d} + c_1 z_1,\quad z_2 = \alpha - \hat x_2,
    \quad \dot\alpha = \ddot x_{1d} + c_1(\dot x_{1d} - \hat x_2),

.. math::
    u = \frac{\dot\alpha + z_1 + c_2 z_2 - f(\hat X)}{g(\hat X)},

which with the exact model gives :math:`\dot z_1 = z_2 - c_1 z_1`, :math:`\dot z_2 = -z_1 -
c_2 z_2` and :math:`\dot V = -c_1 z_1^2 - c_2 z_2^2` for :math:`V = (z_1^2 + z_2^2)/2`.
The f and g of paper Eq 19 with the *nominal* parameters: :math:`f_z = -g`,
:math:`g_z = \cos\hat\phi\cos\hat\theta/m`; :math:`f_{x,y} = 0`, :math:`g_{x,y} = 1` (so
:math:`u_5, u_6` are virtual accelerations, turned into :math:`(\phi_d, \theta_d)` by Eq 18
and the command filter, as for the AFBC); the attitude :math:`f_1 = \dot{\hat\theta}
\dot{\hat\psi} a_1`, :math:`f_2 = \dot{\hat\phi}\dot{\hat\psi} a_3`, :math:`f_3 =
\dot{\hat\phi}\dot{\hat\theta} a_5`, :math:`g = (b_1, b_2, b_3)`. The gyroscopic terms
:math:`a_2 W, a_4 W` are left out: the controller does not measure rotor speeds (the AFBC
does not use them either). The references' second derivatives come from the reference
(``jax.jvp``) for the positions and yaw, and from the command filter for roll and pitch.

Defaults: the paper's position gains (z, x, y: closed-loop poles near 4 and 7 rad/s) and
attitude loops at about 10 rad/s (c1 = c2 = 10 in roll and pitch): the paper's attitude
c1, c2 of 0.3-2 rely on the fuzzy terms, and without them the cascade needs its inner
loop faster than the outer one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from quadjax._base.vecmath import cos
from quadjax.models import plant
from quadjax.models.controllers.base import ControlInputs, Controller
from quadjax.models.controllers.common import (
    FilterState,
    attitude_reference,
    backstepping_polynomial,
    eq18_outputs,
    filter_init,
)
from quadjax.params import OBSERVER_K1, OBSERVER_K2, Params, SimConfig, readonly


class BacksteppingGains(NamedTuple):
    """Each an array of 6 in subsystem order (phi, theta, psi, z, x, y)."""

    c1: np.ndarray = readonly(10.0, 10.0, 5.0, 3.0, 5.0, 3.0)  # position-error gain [1/s]
    c2: np.ndarray = readonly(10.0, 10.0, 8.0, 6.0, 10.0, 6.0)  # velocity-error gain [1/s]
    k1: np.ndarray = OBSERVER_K1  # observer gain
    k2: np.ndarray = OBSERVER_K2  # observer gain


class State(NamedTuple):
    filt: FilterState


def init(dtype=None, batch_shape=()) -> State:
    return State(filter_init(dtype, batch_shape))


def _law(x1d, x1d_dot, x1d_ddot, x1hat, x2hat, c1, c2):
    """alpha_dot + z1 + c2 z2, the part of u before the model is inverted."""
    z1 = x1d - x1hat
    z2 = x1d_dot + c1 * z1 - x2hat
    return x1d_ddot + c1 * (x1d_dot - x2hat) + z1 + c2 * z2


def step(state: State, inputs: ControlInputs, params: Params, config: SimConfig):
    g, p = params.gains, params.nominal
    x1hat, x2hat = inputs.x1hat, inputs.x2hat
    v_pos = _law(inputs.pos_d, inputs.pos_d_dot, inputs.pos_d_ddot, x1hat[3:], x2hat[3:],
                 g.c1[3:], g.c2[3:])  # fmt: skip
    tilt = cos(x1hat[0]) * cos(x1hat[1])
    u4 = p.m * (v_pos[0] + p.g) / tilt
    u5, u6 = v_pos[1], v_pos[2]
    filt, ref = attitude_reference(state.filt, u5, u6, inputs, params, config)
    v_att = _law(ref.att, ref.rate, ref.accel, x1hat[:3], x2hat[:3], g.c1[:3], g.c2[:3])
    dphi, dtheta, dpsi = x2hat[0], x2hat[1], x2hat[2]
    c = plant.coefficients(p)
    f_att = jnp.stack([dtheta * dpsi * c.a1, dphi * dpsi * c.a3, dphi * dtheta * c.a5])
    u_att = (v_att - f_att) / jnp.stack([c.b1, c.b2, c.b3])
    return State(filt), eq18_outputs(u_att, u4, u5, u6, ref)


CONTROLLER = Controller(
    name="backstepping",
    gains=BacksteppingGains,
    init=init,
    step=step,
    positive=("c1", "c2", "k1", "k2"),
    tunable=("c1", "c2", "k1", "k2"),  # the loop with the observer it must stay slower than
    doc="model-based backstepping with the nominal model inverted (no fuzzy, no robust term)",
    loop_polynomial=backstepping_polynomial,
)
