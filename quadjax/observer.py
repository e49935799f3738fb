r"""High-gain observer (paper Eq 37, SPEC 3).

.. math::
    \dot{\hat x}_{1i} = \hat x_{2i} + k_{1i}(y_i - \hat x_{1i}),\qquad
    \dot{\hat x}_{2i} = f_i(\hat X) + g_i(\hat X) u_i + k_{2i}(y_i - \hat x_{1i})

Resolution (SPEC 3): :math:`f_i + g_i u_i` is the plant's acceleration evaluated with the
*nominal* parameters (the observer does not know a perturbed inertia), at the estimated
state, with the realised (saturated) inputs and the gyroscopic speed of the realised rotor
speeds, and with no gust (it is unknown). For x and y this is the full nonlinear
expression of the plant, not the virtual inputs u5, u6. Integrated by explicit Euler at dt.
With an exact model the estimation error obeys :math:`\ddot e + k_1\dot e + k_2 e = 0`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from quadjax import plant


class ObserverState(NamedTuple):
    x1hat: jax.Array  # (6,) estimated pose
    x2hat: jax.Array  # (6,) estimated pose rate


def step(state: ObserverState, y, u, gyro, nominal, k1, k2, dt) -> ObserverState:
    """One Euler step of the observer from measurement ``y`` (6,) and realised inputs ``u`` (4,)."""
    e = y - state.x1hat
    acc = plant.acceleration(state.x1hat, state.x2hat, u, gyro, nominal)
    return ObserverState(
        state.x1hat + dt * (state.x2hat + k1 * e),
        state.x2hat + dt * (acc + k2 * e),
    )
