r"""Fuzzy basis functions (paper Eqs 30-32, docs/modelling.md §2), in the separable softmax form.

Each subsystem has two inputs, each with three Gaussian sets
:math:`\mu(v) = \exp(-((v - c)/s)^2/2)`, and nine product rules normalised by their sum:

.. math::
    \varphi_{ab} = \frac{\mu_a(v_1)\mu_b(v_2)}{\sum_{a'b'}\mu_{a'}(v_1)\mu_{b'}(v_2)}
    = p_a q_b,\qquad p = \mathrm{softmax}(\log\mu(v_1)),\ q = \mathrm{softmax}(\log\mu(v_2)).

The softmax form is exact and never gives 0/0: the naive ratio underflows for inputs far
from every centre (for example :math:`\psi_d = \pi/3` with centres at +-0.26).

**One exponential per input.** The sets are symmetric, centres :math:`(-c, 0, c)` with one
width :math:`s`, so the log-memberships differ from the middle one by :math:`\mp t -
\kappa` with :math:`t = v c / s^2` and :math:`\kappa = c^2 / 2s^2`. With :math:`k =
e^{-\kappa}` (a constant) and :math:`u = e^{-|t|}`, the normalised memberships, from the
set nearest :math:`v` to the farthest, are

.. math::
    (k,\ u,\ k u^2) / (u + k (1 + u^2)),

the softmax multiplied through by :math:`u`: exact, finite for any input (:math:`u \to 0`
gives the nearest set 1), and one exponential instead of three. The branch on the sign of
:math:`t` is written so that its derivative at :math:`t = 0` is the softmax's.
"""

from __future__ import annotations

import jax.numpy as jnp

from quadjax._base.layout import lift, select

ANGLE_CENTRES = (-0.26, 0.0, 0.26)
ANGLE_WIDTH = 0.1
POSITION_CENTRES = (-10.0, 0.0, 10.0)
POSITION_WIDTH = 4.0


def centres_and_widths(dtype=None):
    """Centres (6, 3) and widths (6,) for the subsystems (phi, theta, psi, z, x, y)."""
    c = jnp.asarray([ANGLE_CENTRES] * 3 + [POSITION_CENTRES] * 3, dtype=dtype)
    s = jnp.asarray([ANGLE_WIDTH] * 3 + [POSITION_WIDTH] * 3, dtype=dtype)
    return c, s


def _sets(v, centres, width):
    """The three normalised memberships, set -c, 0, +c, each (n, *batch)."""
    nb = v.ndim - 1
    c, w2 = centres[:, 2], width**2
    t = v * lift(c / w2, nb)
    k = lift(jnp.exp(-0.5 * c**2 / w2), nb)
    ahead = t >= 0  # v is nearer the +c set than the -c one
    u = jnp.exp(-select(ahead, t, -t))
    inv = 1.0 / (u + k * (1.0 + u * u))
    near, far = k * inv, k * (u * u) * inv
    return select(ahead, far, near), u * inv, select(ahead, near, far)


def normalised_sets(v, centres, width):
    """Normalised memberships (n, 3, *batch), summing to 1 over the sets, of the inputs ``v``
    (n, *batch) of ``n`` subsystems with symmetric centres (n, 3), ``(-c, 0, c)``, and
    widths (n,): the one-exponential form of the module docstring."""
    return jnp.stack(_sets(v, centres, width), axis=1)


def rules(v1, v2, centres, width):
    """The nine rule activations of :func:`basis` as a list of nine (n, *batch) arrays (the
    AFBC's step uses them rule by rule, so the (n, 9, *batch) stack is never built)."""
    p, q = _sets(v1, centres, width), _sets(v2, centres, width)
    return [p[a] * q[b] for a in range(3) for b in range(3)]


def basis(v1, v2, centres, width):
    """The nine rule activations (n, 9, *batch) for inputs ``v1``, ``v2`` (n, *batch); they
    sum to 1 over the rules. Rule ``3 a + b`` is set ``a`` of ``v1`` and set ``b`` of ``v2``."""
    return jnp.stack(rules(v1, v2, centres, width), axis=1)
