r"""Fuzzy basis functions (paper Eqs 30-32, SPEC 2), in the separable softmax form.

Each subsystem has two inputs, each with three Gaussian sets
:math:`\mu(v) = \exp(-((v - c)/s)^2/2)`, and nine product rules normalised by their sum:

.. math::
    \varphi_{ab} = \frac{\mu_a(v_1)\mu_b(v_2)}{\sum_{a'b'}\mu_{a'}(v_1)\mu_{b'}(v_2)}
    = p_a q_b,\qquad p = \mathrm{softmax}(\log\mu(v_1)),\ q = \mathrm{softmax}(\log\mu(v_2)).

The softmax form is exact and never gives 0/0: the naive ratio underflows for inputs far
from every centre (for example :math:`\psi_d = \pi/3` with centres at +-0.26).
"""

from __future__ import annotations

import jax.numpy as jnp

ANGLE_CENTRES = (-0.26, 0.0, 0.26)
ANGLE_WIDTH = 0.1
POSITION_CENTRES = (-10.0, 0.0, 10.0)
POSITION_WIDTH = 4.0
_D_MAX = 1e4


def centres_and_widths(dtype=None):
    """Centres (6, 3) and widths (6,) for the subsystems (phi, theta, psi, z, x, y)."""
    c = jnp.asarray([ANGLE_CENTRES] * 3 + [POSITION_CENTRES] * 3, dtype=dtype)
    s = jnp.asarray([ANGLE_WIDTH] * 3 + [POSITION_WIDTH] * 3, dtype=dtype)
    return c, s


def normalised_sets(v, centres, width):
    """Normalised memberships of ``v`` (...,) in three sets: (..., 3), summing to 1."""
    d = (v[..., None] - centres) / width[..., None]
    # Beyond |d| = 1e4 the result is one-hot in any float precision; clipping there keeps
    # d**2 finite for any finite input (1e30, 3e38 in float32) without changing the value.
    d = jnp.clip(d, -_D_MAX, _D_MAX)
    # The 3-way softmax written out element by element: the same numbers as
    # jax.nn.softmax, but no reduction, so XLA fuses it into the surrounding loop
    # (reductions over an axis of 3 become separate, slow kernels on CPU).
    l0, l1, l2 = (-0.5 * d[..., k] ** 2 for k in range(3))
    top = jnp.maximum(jnp.maximum(l0, l1), l2)
    e0, e1, e2 = jnp.exp(l0 - top), jnp.exp(l1 - top), jnp.exp(l2 - top)
    total = e0 + e1 + e2
    return jnp.stack([e0 / total, e1 / total, e2 / total], axis=-1)


def basis(v1, v2, centres, width):
    """The nine rule activations (..., 9) for inputs ``v1``, ``v2`` (...,): sum to 1."""
    p = normalised_sets(v1, centres, width)
    q = normalised_sets(v2, centres, width)
    return (p[..., :, None] * q[..., None, :]).reshape(*p.shape[:-1], 9)


def weighted_sum(theta, phi):
    """Theta^T phi over the nine rules, (...,), written as explicit adds (no reduction)."""
    out = theta[..., 0] * phi[..., 0]
    for k in range(1, 9):
        out = out + theta[..., k] * phi[..., k]
    return out
