r"""Li-ion battery (paper Sec. 2.2, SPEC 5): the generic model of Tremblay and Dessaint.

With :math:`it = \int I\,dt` [Ah], :math:`i^*` the current through a first-order lag of time
constant :math:`\tau`, and :math:`\mathrm{SOC} = 100\,(1 - it/Q)`:

.. math::
    V = E_0 - K\frac{Q}{Q - it}\,i^* - K\frac{Q}{Q - it}\,it + A e^{-B\,it} - R\,I
    \quad (i^* \ge 0),

and for charge (:math:`i^* < 0`) the first polarisation term uses :math:`K Q/(it + 0.1 Q)`.
The current comes from the rotor power, :math:`I = P/(\kappa V)`, with the previous step's
voltage (no algebraic loop).

Parameter extraction (resolution): :math:`A = V_{full} - V_{exp}`, :math:`B = 3/Q_{exp}`,
:math:`R = 0.01\,V_{nom}/Q`, and :math:`E_0, K` chosen so that the zero-current curve passes
through the datasheet points, :math:`V(0) = V_{full}` and :math:`V(Q_{nom}) = V_{nom}`:

.. math::
    E_0 = V_{full} - A,\qquad
    K = (E_0 - V_{nom} + A e^{-B Q_{nom}})\frac{Q - Q_{nom}}{Q\,Q_{nom}}.

SPEC 5's :math:`E_0 = V_{full} + K + R I_{nom} - A` comes from the 2007 form of the model
(polarisation :math:`KQ/(Q - it)` without the current factor); with the 2009 form written
above it would put the full-charge rest voltage at 25.4 V, not :math:`V_{full}`. Either way
a 21.6 V pack sits near 25 V when full: the paper's plotted 22.6 -> 21.8 V cannot come from
standard parameters, and we match the physics, not the plot.

Guards: :math:`it` is clipped below :math:`0.999\,Q` inside the formulas, the current uses
:math:`\max(V, V_{cut})`, and once the voltage reaches the cut-off (or the charge is spent)
the pack is flagged empty for good. Nothing here produces NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax.params import BatteryParams

_IT_MAX = 0.999  # fraction of Q the formulas see at most


class BatteryModel(NamedTuple):
    e0: jax.Array  # () battery constant voltage [V]
    k: jax.Array  # () polarisation constant [V/Ah]
    a: jax.Array  # () exponential-zone amplitude [V]
    b: jax.Array  # () exponential-zone time constant inverse [1/Ah]
    r: jax.Array  # () internal resistance [Ohm]
    q: jax.Array  # () capacity [Ah]


class BatteryState(NamedTuple):
    it: jax.Array  # () extracted charge [Ah]
    i_filt: jax.Array  # () filtered current i* [A]
    voltage: jax.Array  # () terminal voltage [V]
    empty: jax.Array  # () bool, the pack reached its cut-off


def derive(bp: BatteryParams) -> BatteryModel:
    """Model constants from datasheet values (see the module docstring)."""
    q = jnp.asarray(bp.q, jnp.result_type(float))
    v_nom = bp.v_nom
    v_full, v_exp = bp.v_full_ratio * v_nom, bp.v_exp_ratio * v_nom
    q_nom, q_exp = bp.q_nom_ratio * q, bp.q_exp_ratio * q
    a = v_full - v_exp
    b = 3.0 / q_exp
    e0 = v_full - a
    k = (e0 - v_nom + a * jnp.exp(-b * q_nom)) * (q - q_nom) / (q * q_nom)
    r = bp.r_ratio * v_nom / q
    return BatteryModel(*(jnp.asarray(x, q.dtype) for x in (e0, k, a, b, r, q)))


def voltage(m: BatteryModel, it, i_filt, current):
    """Terminal voltage [V] at extracted charge ``it`` [Ah], filtered and actual current [A]."""
    itc = jnp.clip(it, 0.0, _IT_MAX * m.q)
    discharge = m.k * m.q / (m.q - itc)
    charge = m.k * m.q / (itc + 0.1 * m.q)
    polarisation = jnp.where(i_filt >= 0, discharge, charge) * i_filt
    v = m.e0 - polarisation - discharge * itc + m.a * jnp.exp(-m.b * itc) - m.r * current
    return jnp.maximum(v, 0.0)


def soc(m: BatteryModel, it):
    """State of charge [%], clipped to [0, 100]."""
    return jnp.clip(100.0 * (1.0 - it / m.q), 0.0, 100.0)


def init(m: BatteryModel, bp: BatteryParams) -> BatteryState:
    it = (1.0 - jnp.asarray(bp.soc0, m.q.dtype) / 100.0) * m.q
    zero = jnp.zeros_like(it)
    return BatteryState(it, zero, voltage(m, it, zero, zero), jnp.zeros((), bool))


def step(s: BatteryState, power, m: BatteryModel, bp: BatteryParams, dt):
    """One Euler step from rotor power ``power`` [W]; returns (new state, current [A])."""
    current = power / (bp.kappa * jnp.maximum(s.voltage, bp.v_cutoff))
    it = s.it + current * dt / 3600.0
    i_filt = s.i_filt + dt / bp.tau * (current - s.i_filt)
    v = voltage(m, it, i_filt, current)
    empty = s.empty | (v <= bp.v_cutoff) | (it >= _IT_MAX * m.q)
    return BatteryState(it, i_filt, v, empty), current
