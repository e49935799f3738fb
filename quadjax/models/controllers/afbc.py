r"""Observer-based adaptive fuzzy backstepping controller, AFBC (paper Eqs 18, 21, 41-46, docs/modelling.md §2).

Per subsystem :math:`i`, with desired :math:`x_{1d,i}` and its rate, and the observer's
estimates :math:`\hat x_{1i}, \hat x_{2i}` (velocities are not measured):

.. math::
    z_{1i} = x_{1d,i} - \hat x_{1i},\quad \alpha_i = \dot x_{1d,i} + c_{1i} z_{1i},\quad
    z_{2i} = \alpha_i - \hat x_{2i}

.. math::
    u_i = \Theta_i^\top \varphi_i(x_{F,i}) + \hat\epsilon_i \tanh(z_{2i}/\iota_i) + c_{2i} z_{2i}

.. math::
    \dot\Theta_i = \gamma_i z_{2i}\varphi_i - \sigma_{1i}\Theta_i,\qquad
    \dot{\hat\epsilon}_i = \eta_i z_{2i}\tanh(z_{2i}/\iota_i) - \sigma_{2i}\hat\epsilon_i

Fuzzy inputs (paper Sec. 5): :math:`(\hat x_{1i}, \hat x_{2i})` for the angles,
:math:`(z_{1i}, \dot x_{1d,i} - \hat x_{2i})` for the positions.

Order inside one step: the position loops (z, x, y) give :math:`u_4, u_5, u_6`; the
virtual control (Eq 18, with :math:`\hat\psi`) turns :math:`u_5, u_6` into
:math:`(\phi_d, \theta_d)`; the attitude loops give :math:`u_1, u_2, u_3`.

Decision (docs/modelling.md §2): the attitude loops need the rate of :math:`(\phi_d, \theta_d)`, which
the paper never defines. Default: a second-order command filter per angle,
:math:`\ddot r = \omega_n^2(r_d - r) - 2\zeta\omega_n\dot r`, whose :math:`(r, \dot r)` are the
attitude loops' reference and rate; option: a backward difference of :math:`r_d` (zero at
the first step). All laws are integrated by explicit Euler at dt.

Its gains pytree is :class:`quadjax.params.Gains` (the paper's values, Sec. 5), which also
holds the shared observer's k1, k2.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax._base.layout import zeros
from quadjax.models import fuzzy
from quadjax.models.controllers.base import ControlInputs, Controller
from quadjax.models.controllers.common import (
    FilterState,
    attitude_reference,
    backstepping_polynomial,
    eq18_outputs,
    filter_init,
)
from quadjax.params import Gains, Params, SimConfig


class ControllerState(NamedTuple):
    """Kept per group of loops, attitude (phi, theta, psi) and position (z, x, y), as the
    step computes them (a concatenation of the two would copy the weights every step)."""

    # The fuzzy weights Theta_i, rule by rule: nine (3, *batch) leaves per group, not one
    # (3, 9, *batch) array, so that a rule's update is one contiguous loop of its own
    theta_att: tuple  # 9 x (3, *batch), the attitude loops' weights of rules 0..8
    theta_pos: tuple  # 9 x (3, *batch), the position loops'

    eps_att: jax.Array  # (3, *batch) robust-term gains epsilon_hat_i, attitude loops
    eps_pos: jax.Array  # (3, *batch) position loops
    filt: FilterState  # the command filter of (phi_d, theta_d)


def init(dtype=None, batch_shape=()) -> ControllerState:
    z = zeros((3,), batch_shape, dtype)
    rules = tuple(z for _ in range(9))
    return ControllerState(rules, rules, z, z, filter_init(dtype, batch_shape))


def _loops(x1d, x1d_dot, x1hat, x2hat, theta, eps, g: Gains, centres, widths, dt, position):
    """Backstepping, fuzzy, robust and PD terms of a group of subsystems, and the Euler step
    of its adaptive laws: states (n, *batch), weights ``theta`` nine (n, *batch) leaves, one
    per rule. Returns ``(u, theta_next, eps_next)``."""
    z1 = x1d - x1hat
    alpha = x1d_dot + g.c1 * z1
    z2 = alpha - x2hat
    if position:
        phi = fuzzy.rules(z1, x1d_dot - x2hat, centres, widths)
    else:
        phi = fuzzy.rules(x1hat, x2hat, centres, widths)
    robust = jnp.tanh(z2 / g.iota)
    u = sum(theta[k] * phi[k] for k in range(9)) + eps * robust + g.c2 * z2  # Theta^T phi
    theta_next = tuple(
        theta[k] + dt * (g.gamma * z2 * phi[k] - g.sigma1 * theta[k]) for k in range(9)
    )
    eps_next = eps + dt * (g.eta * z2 * robust - g.sigma2 * eps)
    return u, theta_next, eps_next


def step(state: ControllerState, inputs: ControlInputs, params: Params, config: SimConfig):
    """One controller step: ``(new_state, ControlOutputs)``; ``u`` is the commanded
    ``(u1, u2, u3, u4)`` [N], ``u_xy`` the position loops' ``(u5, u6)``."""
    gains, dt = params.gains, config.dt
    x1hat, x2hat = inputs.x1hat, inputs.x2hat
    centres, widths = fuzzy.centres_and_widths(x1hat.dtype)
    g_att = jax.tree_util.tree_map(lambda a: a[:3], gains)
    g_pos = jax.tree_util.tree_map(lambda a: a[3:], gains)

    u_pos, theta_pos, eps_pos = _loops(
        inputs.pos_d, inputs.pos_d_dot, x1hat[3:], x2hat[3:], state.theta_pos, state.eps_pos,
        g_pos, centres[3:], widths[3:], dt, position=True,
    )  # fmt: skip
    u4, u5, u6 = u_pos[0], u_pos[1], u_pos[2]
    filt, ref = attitude_reference(state.filt, u5, u6, inputs, params, config)
    u_att, theta_att, eps_att = _loops(
        ref.att, ref.rate, x1hat[:3], x2hat[:3], state.theta_att, state.eps_att, g_att,
        centres[:3], widths[:3], dt, position=False,
    )  # fmt: skip

    new_state = ControllerState(theta_att, theta_pos, eps_att, eps_pos, filt)
    # The outputs are materialised (an optimisation barrier: the same values and
    # derivatives). Otherwise XLA fuses the whole fuzzy law into each of the four rows of
    # the rotor mixing that reads u, and computes it once per rotor. With the barrier,
    # sweeps ran 1.08-1.23x faster (docs/performance.md#control-law). The other controllers' cheaper laws
    # measured no faster with it (the plain backstepping 7-10 % slower): they go without.
    return new_state, jax.lax.optimization_barrier(eq18_outputs(u_att, u4, u5, u6, ref))


CONTROLLER = Controller(
    name="afbc",
    gains=Gains,
    init=init,
    step=step,
    positive=("c1", "c2", "iota", "k1", "k2"),
    nonnegative=("gamma", "sigma1", "eta", "sigma2"),
    tunable=(
        "c1",
        "c2",
        "gamma",
        "k1",
        "k2",
    ),  # the loop with the observer it must stay slower than
    doc="the paper's observer-based adaptive fuzzy backstepping controller",
    loop_polynomial=backstepping_polynomial,
)
