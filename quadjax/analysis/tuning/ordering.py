r"""The pole-ordering penalty of tuning: the observer must stay faster than the loop it feeds.

Per channel, the observer's error poles are the roots of :math:`s^2 + k_1 s + k_2`, and the
loop's those of the polynomial the controller declares
(:attr:`~quadjax.models.controllers.Controller.loop_polynomial`; the backstepping error system
:math:`s^2 + (c_1 + c_2)s + c_1c_2 + 1`, PID :math:`s^2 + k_d s + k_p`). The ratio r =
(observer's slowest pole rate) / (loop's slowest pole rate) must stay at or above
:math:`r_{min} = \min(1, r_{start})`. The paper's own x channel starts at r = 0.77 (observer
4 rad/s, loop 5.2 rad/s), so the bound is the starting ratio where the start already breaks
the order, 1 elsewhere (docs/modelling.md, "Tuning"). It is a penalty :math:`P_{order} =
w_o \sum_i \max(0, r_{min,i} - r_i)^2` with :math:`w_o = 100` (a ratio 0.1 below the bound
costs 1, more than the whole cost J of a 10 s flight at the paper's gains, about 0.6), and a
validated point whose ratio falls more than ``ORDER_SLACK`` below the bound is never
returned as best. A controller that declares no loop polynomial has no penalty.
"""

from __future__ import annotations

import jax.numpy as jnp

from quadjax._base.numerics import array_module
from quadjax.models.controllers import controller_of

ORDER_WEIGHT = 100.0  # w_o
ORDER_SLACK = 0.02  # a validated point more than this below the bound is not returned


def slowest_rate(a1, a0):
    """The slowest decay rate of the roots of s^2 + a1 s + a0 (a1, a0 > 0): (a1 - sqrt(a1^2 -
    4 a0)) / 2 for real roots, a1 / 2 for complex ones; the square root's gradient is kept
    finite on both sides (double where)."""
    xp = array_module(a1, a0)
    disc = a1**2 - 4.0 * a0
    real = disc > 0
    root = xp.sqrt(xp.where(real, disc, 1.0))
    return xp.where(real, 0.5 * (a1 - root), 0.5 * a1)


def order_ratios(gains):
    """Per channel (6,): the observer's slowest pole rate over the loop's, or None where the
    controller of ``gains`` declares no loop polynomial."""
    poly = controller_of(gains).loop_polynomial
    if not callable(poly):  # None: no loop polynomial (register refuses the undeclared)
        return None
    return slowest_rate(gains.k1, gains.k2) / slowest_rate(*poly(gains))


def order_bound(gains):
    """r_min per channel for starting ``gains``: min(1, r_start) (ones without a loop)."""
    r0 = order_ratios(gains)
    return array_module(gains).ones(6) if r0 is None else array_module(r0).minimum(1.0, r0)


def order_penalty(gains, bound):
    """P_order = w_o sum_i max(0, bound_i - r_i)^2 (zero without a loop polynomial)."""
    r = order_ratios(gains)
    if r is None:
        return jnp.zeros(())
    return ORDER_WEIGHT * jnp.sum(jnp.maximum(bound - r, 0.0) ** 2, axis=0)


def order_ok(gains, bound) -> bool:
    """Whether ``gains`` keep the ordering within ``ORDER_SLACK`` of ``bound``."""
    r = order_ratios(gains)
    return r is None or bool(array_module(r, bound).all(r >= bound - ORDER_SLACK))
