r"""High-gain observer (paper Eq 37, docs/modelling.md §3).

.. math::
    \dot{\hat x}_{1i} = \hat x_{2i} + k_{1i}(y_i - \hat x_{1i}),\qquad
    \dot{\hat x}_{2i} = f_i(\hat X) + g_i(\hat X) u_i + k_{2i}(y_i - \hat x_{1i})

Decision (docs/modelling.md §3): :math:`f_i, g_i` are evaluated with the *nominal* parameters (the
observer does not know a perturbed inertia), at the estimated state and with no gust (it
is unknown). Channel by channel:

- :math:`\phi, \theta, \psi, z` (i = 1..4): the plant's acceleration with the realised
  (saturated) inputs :math:`u_1..u_4` and the gyroscopic speed of the realised rotor speeds,
  :math:`g_4 = \cos\hat\phi\cos\hat\theta/m`.
- :math:`x, y` (i = 5, 6), :attr:`~quadjax.params.ObserverXY.VIRTUAL`, **the default and
  the paper's form**: the paper's subsystem form lists :math:`f_5 = f_6 = 0`,
  :math:`g_5 = g_6 = 1` right under Eq 19, so the input is the virtual control exactly as
  the position loops computed it, :math:`\dot{\hat x}_{2,5} = u_5 + k_{2,5}(y_5 - \hat
  x_{1,5})`.
- :attr:`~quadjax.params.ObserverXY.THRUST` (an option, the alternative reading): the plant's
  full expression :math:`(u_4/m)(C_\phi S_\theta C_\psi + S_\phi S_\psi)` (and its y twin)
  at the *estimated* attitude. It exists to reproduce and study that reading: it couples
  the position estimate to the attitude estimate, and with a nominal-model observer a
  lighter roll or pitch axis then grows an x-pitch oscillation that flips about one flight
  in four of a +-40 % inertia sweep, and scenario 3 pitches to about 50 deg. The paper's
  form flips none of those flights.

Integrated by explicit Euler at dt. With an exact model the estimation error obeys
:math:`\ddot e + k_1\dot e + k_2 e = 0`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax.models import plant
from quadjax.params import ObserverXY, Params, SimConfig


class ObserverState(NamedTuple):
    x1hat: jax.Array  # (6,) estimated pose
    x2hat: jax.Array  # (6,) estimated pose rate


class ObserverInputs(NamedTuple):
    y: jax.Array  # (6,) measured pose at t_k
    u: jax.Array  # (4,) realised inputs (u1..u4) [N]
    gyro: jax.Array  # () gyroscopic speed of the realised rotor speeds [rad/s]
    u_xy: jax.Array  # (2,) the controller's (u5, u6), the x and y channels' input


def step(state: ObserverState, inputs: ObserverInputs, params: Params, config: SimConfig):
    """One Euler step of the observer with the nominal model ``params.nominal`` and the
    gains ``params.gains.k1, k2``; ``config.observer_xy`` picks what drives the x and y
    channels (see the module docstring). Returns ``(next_state, innovation y - x1hat)``."""
    k1, k2, dt = params.gains.k1, params.gains.k2, config.dt
    e = inputs.y - state.x1hat
    acc = plant.acceleration(state.x1hat, state.x2hat, inputs.u, inputs.gyro, params.nominal)
    if ObserverXY(config.observer_xy) is ObserverXY.VIRTUAL:
        acc = jnp.concatenate([acc[:4], inputs.u_xy])  # f5 = f6 = 0, g5 = g6 = 1 (paper Eq 19)
    nxt = ObserverState(
        state.x1hat + dt * (state.x2hat + k1 * e), state.x2hat + dt * (acc + k2 * e)
    )
    return nxt, e
