r"""Fuzzy basis functions (paper Eqs 30-32, docs/modelling.md §2), in the separable softmax form.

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

from quadjax.layout import lift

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
    """Normalised memberships (n, 3, *batch), summing to 1 over the sets, of the inputs ``v``
    (n, *batch) of ``n`` subsystems with centres (n, 3) and widths (n,)."""
    nb = v.ndim - 1
    w = lift(width, nb)
    # Beyond |d| = 1e4 the result is one-hot in any float precision; clipping there keeps
    # d**2 finite for any finite input (1e30, 3e38 in float32) without changing the value.
    d = [jnp.clip((v - lift(centres[:, k], nb)) / w, -_D_MAX, _D_MAX) for k in range(3)]
    # The 3-way softmax written out element by element: the same numbers as
    # jax.nn.softmax, but no reduction over the sets, so it fuses into the step's loop.
    l0, l1, l2 = (-0.5 * dk**2 for dk in d)
    top = jnp.maximum(jnp.maximum(l0, l1), l2)
    e0, e1, e2 = jnp.exp(l0 - top), jnp.exp(l1 - top), jnp.exp(l2 - top)
    total = e0 + e1 + e2
    return jnp.stack([e0 / total, e1 / total, e2 / total], axis=1)


def rules(v1, v2, centres, width):
    """The nine rule activations of :func:`basis` as a list of nine (n, *batch) arrays (the
    AFBC's step uses them rule by rule, so the (n, 9, *batch) stack is never built)."""
    p = normalised_sets(v1, centres, width)
    q = normalised_sets(v2, centres, width)
    return [p[:, a] * q[:, b] for a in range(3) for b in range(3)]


def basis(v1, v2, centres, width):
    """The nine rule activations (n, 9, *batch) for inputs ``v1``, ``v2`` (n, *batch); they
    sum to 1 over the rules. Rule ``3 a + b`` is set ``a`` of ``v1`` and set ``b`` of ``v2``."""
    return jnp.stack(rules(v1, v2, centres, width), axis=1)
