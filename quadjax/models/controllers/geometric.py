r"""Geometric tracking control on SE(3) (Lee, Leok and McClamroch, "Geometric tracking
control of a quadrotor UAV on SE(3)", IEEE CDC 2010), the controller RotorPy ships as its
SE(3) controller and crazyflow in Mellinger's form.

With the observer's position and velocity estimates, errors
:math:`e_x = x - x_d`, :math:`e_v = \dot x - \dot x_d` (world frame, z up here, so gravity
enters with a plus sign where Lee's z-down frame has a minus):

.. math::
    F_d = -k_x e_x - k_v e_v + m g e_3 + m\ddot x_d,\qquad f = F_d\cdot R e_3,

desired attitude :math:`b_{3d} = F_d/\lVert F_d\rVert`, :math:`b_{1c} = (\cos\psi_d,
\sin\psi_d, 0)`, :math:`b_{2d} = b_{3d}\times b_{1c}/\lVert\cdot\rVert`,
:math:`b_{1d} = b_{2d}\times b_{3d}`, :math:`R_d = [b_{1d}\ b_{2d}\ b_{3d}]`, and

.. math::
    e_R = \tfrac12 (R_d^\top R - R^\top R_d)^\vee,\quad e_\Omega = \Omega - R^\top R_d\Omega_d,
    \quad M = -k_R e_R - k_\Omega e_\Omega + \Omega\times J\Omega.

**Mapping onto this plant's Euler-angle model** (docs/modelling.md §1): :math:`R = R_z(\hat\psi)
R_y(\hat\theta) R_x(\hat\phi)` of the estimated angles, the rotation whose third column is
the plant's thrust direction in its x and y equations. The paper's model takes the Euler
rates as body rates (its :math:`\ddot\phi = \dot\theta\dot\psi a_1 + b_1 u_1` is Euler's
rigid-body equation with :math:`\Omega = (\dot\phi, \dot\theta, \dot\psi)`), so
:math:`\Omega = (\dot{\hat\phi}, \dot{\hat\theta}, \dot{\hat\psi})`, the term
:math:`\Omega\times J\Omega` cancels the plant's :math:`a_1, a_3, a_5` terms exactly, and
the moments map to the inputs as :math:`u_{1,2} = M_{1,2}/l`, :math:`u_3 = M_3 b/d`,
:math:`u_4 = f`. The desired angular velocity is the yaw rate alone, :math:`\Omega_d = (0,
0, \dot\psi_d)` (differentiating :math:`R_d` needs the jerk, which the observer does not
give; :math:`\dot\Omega_d` is taken as 0), the usual simplification. The commanded
horizontal acceleration :math:`F_{d,xy}/m` is the observer's x, y input (docs/modelling.md §3), and
:math:`R_d`'s roll and pitch are reported as the desired attitude. The gyroscopic rotor
term :math:`a_2 W` is not cancelled (no rotor-speed measurement).

Gains: ``kx, kv`` per world axis (x, y, z) [N/m, N s/m], ``kR, kOmega`` per body axis
[N m/rad, N m s/rad], and the shared observer's ``k1, k2``. Defaults, critically damped
for the paper's mass and nominal inertia: position loops at 4 rad/s (about the paper's
AFBC position loops), attitude at 20 rad/s in roll and pitch (the command filter's
bandwidth; at 12 rad/s scenario 3's +40 % inertia costs 41 cm of error, at 20 rad/s 2 cm)
and 8 rad/s in yaw.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from quadjax._base.vecmath import sincos
from quadjax.models.controllers.base import ControlInputs, Controller, ControlOutputs
from quadjax.params import OBSERVER_K1, OBSERVER_K2, Params, PhysParams, SimConfig, readonly

_NOMINAL = PhysParams()  # the paper's mass and inertia set the default gains
_M, _IX, _IZ = _NOMINAL.m, _NOMINAL.ix, _NOMINAL.iz


class GeometricGains(NamedTuple):
    kx: np.ndarray = readonly(16 * _M, 16 * _M, 16 * _M)  # (x, y, z) position gain [N/m]
    kv: np.ndarray = readonly(8 * _M, 8 * _M, 8 * _M)  # (x, y, z) velocity gain [N s/m]
    kR: np.ndarray = readonly(400 * _IX, 400 * _IX, 64 * _IZ)  # (roll, pitch, yaw) [N m/rad]
    kOmega: np.ndarray = readonly(40 * _IX, 40 * _IX, 16 * _IZ)  # [N m s/rad]
    k1: np.ndarray = OBSERVER_K1  # observer gain
    k2: np.ndarray = OBSERVER_K2  # observer gain


class State(NamedTuple):
    pass


def init(dtype=None, batch_shape=()) -> State:
    return State()


# 3-vectors and 3x3 matrices, components first (a vector (3, *batch), a matrix (3, 3,
# *batch)), written out component by component: no reduction over an axis of 3.


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                      a[0] * b[1] - a[1] * b[0]])  # fmt: skip


def _unit(v):
    return v / jnp.sqrt(_dot(v, v))


def _tmul(a, b):
    """A^T B."""
    return jnp.stack([jnp.stack([_dot(a[:, i], b[:, j]) for j in range(3)]) for i in range(3)])


def _tvec(a, v):
    """A^T v."""
    return jnp.stack([_dot(a[:, i], v) for i in range(3)])


def rotation(phi, theta, psi):
    """R = Rz(psi) Ry(theta) Rx(phi) (3, 3, *batch)."""
    (sf, cf), (st, ct), (sp, cp) = sincos(phi), sincos(theta), sincos(psi)
    return jnp.stack([
        jnp.stack([cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf]),
        jnp.stack([sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf]),
        jnp.stack([-st, ct * sf, ct * cf]),
    ])  # fmt: skip


def _vee(s):
    return jnp.stack([s[2, 1], s[0, 2], s[1, 0]])


def step(state: State, inputs: ControlInputs, params: Params, config: SimConfig):
    g, p = params.gains, params.nominal
    x1hat, x2hat = inputs.x1hat, inputs.x2hat
    xyz = lambda v: jnp.stack([v[1], v[2], v[0]])  # noqa: E731  (z, x, y) -> (x, y, z)
    e_x = jnp.stack([x1hat[4], x1hat[5], x1hat[3]]) - xyz(inputs.pos_d)
    e_v = jnp.stack([x2hat[4], x2hat[5], x2hat[3]]) - xyz(inputs.pos_d_dot)
    a_d = xyz(inputs.pos_d_ddot)
    f_pd = -g.kx * e_x - g.kv * e_v
    # F_d = -kx e_x - kv e_v + m g e3 + m a_d
    f_d = jnp.stack([f_pd[0] + p.m * a_d[0], f_pd[1] + p.m * a_d[1],
                     f_pd[2] + p.m * (p.g + a_d[2])])  # fmt: skip

    r = rotation(x1hat[0], x1hat[1], x1hat[2])
    thrust = _dot(f_d, r[:, 2])
    b3d = _unit(f_d)
    zero = jnp.zeros_like(inputs.psi_d)
    b1c = jnp.stack([jnp.cos(inputs.psi_d), jnp.sin(inputs.psi_d), zero])
    b2d = _unit(_cross(b3d, b1c))
    rd = jnp.stack([_cross(b2d, b3d), b2d, b3d], axis=1)  # columns b1d, b2d, b3d

    e_r = 0.5 * _vee(_tmul(rd, r) - _tmul(r, rd))
    omega = x2hat[:3]
    omega_d = jnp.stack([zero, zero, inputs.psi_d_dot])
    # R^T R_d Omega_d
    e_w = omega - _tvec(r, jnp.stack([_dot(rd[i], omega_d) for i in range(3)]))
    j_omega = jnp.stack([p.ix * omega[0], p.iy * omega[1], p.iz * omega[2]])
    moment = -g.kR * e_r - g.kOmega * e_w + _cross(omega, j_omega)
    u = jnp.stack([moment[0] / p.l, moment[1] / p.l, moment[2] * p.b / p.d, thrust])
    att_d = jnp.stack([jnp.arctan2(rd[2, 1], rd[2, 2]), -jnp.arcsin(jnp.clip(rd[2, 0], -1, 1)),
                       inputs.psi_d])  # fmt: skip
    return state, ControlOutputs(u, f_d[:2] / p.m, att_d)


CONTROLLER = Controller(
    name="geometric",
    gains=GeometricGains,
    init=init,
    step=step,
    positive=("kx", "kv", "kR", "kOmega", "k1", "k2"),
    tunable=("kx", "kv", "kR", "kOmega"),
    doc="geometric SE(3) tracking control (Lee, Leok and McClamroch 2010)",
    loop_polynomial=None,  # no per-channel loop pair: no ordering
)
