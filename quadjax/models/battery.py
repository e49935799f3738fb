r"""Li-ion battery (paper Sec. 2.2, docs/modelling.md §5): the generic model of Tremblay and Dessaint.

With :math:`it = \int I\,dt` [Ah], :math:`i^*` the current through a first-order lag of time
constant :math:`\tau`, and :math:`\mathrm{SOC} = 100\,(1 - it/Q)`:

.. math::
    V = E_0 - K\frac{Q}{Q - it}\,i^* - K\frac{Q}{Q - it}\,it + A e^{-B\,it} - R\,I
    \quad (i^* \ge 0),

and for charge (:math:`i^* < 0`) the first polarisation term uses :math:`K Q/(it + 0.1 Q)`.
In a flight the current comes from the rotor power, :math:`I = P/(\kappa V)`, with the
previous step's voltage (no algebraic loop).

**Datasheet to pack.** :class:`~quadjax.params.BatteryParams` holds one cell's datasheet
points in absolute units (V_full; V_exp, Q_exp; V_nom, Q_nom; Q; R; the typical discharge
current I_typ; the cut-off) and the cells in series ``s`` and parallel ``p``. The pack has
voltages x s, charges and currents x p, and resistance R s / p; the model constants are then
extracted from the pack's points (the same as extracting per cell and scaling: E0, A x s,
K x s/p, B / p).

**Extraction** (:class:`~quadjax.params.BatteryExtraction`, a static choice in
:class:`~quadjax.params.SimConfig`), both with :math:`A = V_{full} - V_{exp}`,
:math:`B = 3/Q_{exp}`:

- ``matlab`` (default): Tremblay and Dessaint (2009), as MATLAB's Simscape battery block
  documents it,

  .. math::
      E_0 = V_{full} + R I_{typ} - A,\qquad
      K = (E_0 - V_{nom} - R I_{typ} + A e^{-B Q_{nom}})
          \frac{Q - Q_{nom}}{Q\,(Q_{nom} + I_{typ})}.

  A fresh pack discharged at I_typ starts at V_full (the filtered current is still 0) and
  passes the nominal point (Q_nom, V_nom) exactly once i* has settled to I_typ. The
  exponential point is matched to the model's documented accuracy only (the exponential
  term has decayed by e^-3 there, and the polarisation adds K Q/(Q - Q_exp) (Q_exp + I_typ)).
- ``zero_current``: the *rest* curve (I = i* = 0) passes through the points,
  :math:`E_0 = V_{full} - A`, :math:`K = (E_0 - V_{nom} + A e^{-B Q_{nom}})(Q - Q_{nom})/(Q
  Q_{nom})`. It ignores the typical current the datasheet curve was taken at, so a pack
  discharged at I_typ crosses V_nom early by about R I_typ plus the polarisation K I_typ.

The 2007 form of the model extracts :math:`E_0 = V_{full} + K + R I_{nom} - A` (its
polarisation :math:`K Q/(Q - it)` has no current factor); MATLAB documents the form above
for the 2009 model that this module implements (docs/modelling.md §5). Either way a 21.6 V pack sits near
25 V when full: the paper's plotted 22.6 -> 21.8 V cannot come from standard parameters,
and we match the physics, not the plot.

Guards: :math:`it` is clipped below :math:`0.999\,Q` inside the formulas, the current uses
:math:`\max(V, V_{cut})`, and once the voltage reaches the cut-off (or the charge is spent)
the pack is flagged empty for good. Nothing here produces NaN.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from quadjax._base import numerics
from quadjax._base.validation import check_choice, check_positive, check_range, fail
from quadjax.params import BatteryExtraction, BatteryParams, SimConfig

_IT_MAX = 0.999  # fraction of Q the formulas see at most


class BatteryModel(NamedTuple):
    """Pack constants derived once per flight from the datasheet (:func:`derive`)."""

    e0: jax.Array  # () battery constant voltage [V]
    k: jax.Array  # () polarisation constant [V/Ah]
    a: jax.Array  # () exponential-zone amplitude [V]
    b: jax.Array  # () exponential-zone time constant inverse [1/Ah]
    r: jax.Array  # () internal resistance [Ohm]
    q: jax.Array  # () capacity [Ah]
    v_full: jax.Array  # () fully charged voltage [V]
    v_cutoff: jax.Array  # () cut-off voltage [V]
    tau: jax.Array  # () current-filter response time [s]
    kappa: jax.Array  # () energy efficiency, I = P / (kappa V)
    soc0: jax.Array  # () initial state of charge [%]


class BatteryState(NamedTuple):
    it: jax.Array  # () extracted charge [Ah]
    it_c: jax.Array  # () its compensation term (Kahan summation, see advance)
    i_filt: jax.Array  # () filtered current i* [A]
    voltage: jax.Array  # () terminal voltage [V]
    empty: jax.Array  # () bool, the pack reached its cut-off


class Pack(NamedTuple):
    """The pack's datasheet points: cell voltages x series, charges and currents x
    parallel, resistance x series / parallel."""

    v_full: Any
    v_exp: Any
    q_exp: Any
    v_nom: Any
    q_nom: Any
    q: Any
    r: Any
    i_typ: Any
    v_cutoff: Any


def pack(bp: BatteryParams) -> Pack:
    s, p = bp.series, bp.parallel
    return Pack(
        bp.v_full * s, bp.v_exp * s, bp.q_exp * p, bp.v_nom * s, bp.q_nom * p, bp.q * p,
        bp.r * s / p, bp.i_typ * p, bp.v_cutoff * s,
    )  # fmt: skip


def extract(pk: Pack, extraction: BatteryExtraction = BatteryExtraction.MATLAB):
    """(E0, K, A, B) from a pack's datasheet points (see the module docstring)."""
    a = pk.v_full - pk.v_exp
    b = 3.0 / pk.q_exp
    # the datasheet check passes Python floats: they stay floats, no JAX op to compile
    tail = a * (math.exp if isinstance(b, float) else jnp.exp)(-b * pk.q_nom)
    if BatteryExtraction(extraction) is BatteryExtraction.MATLAB:
        e0 = pk.v_full + pk.r * pk.i_typ - a
        k = (
            (e0 - pk.v_nom - pk.r * pk.i_typ + tail)
            * (pk.q - pk.q_nom)
            / (pk.q * (pk.q_nom + pk.i_typ))
        )
    else:
        e0 = pk.v_full - a
        k = (e0 - pk.v_nom + tail) * (pk.q - pk.q_nom) / (pk.q * pk.q_nom)
    return e0, k, a, b


def derive(bp: BatteryParams, extraction=BatteryExtraction.MATLAB) -> BatteryModel:
    """Pack model constants from a cell's datasheet values and the pack layout."""
    dtype = jnp.result_type(jnp.asarray(bp.q).dtype, float)
    pk = Pack(*(jnp.asarray(x, dtype) for x in pack(bp)))
    e0, k, a, b = extract(pk, extraction)
    return BatteryModel(
        *(
            jnp.asarray(x, dtype)
            for x in (e0, k, a, b, pk.r, pk.q, pk.v_full, pk.v_cutoff, bp.tau, bp.kappa, bp.soc0)
        )
    )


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


def init(m: BatteryModel, batch_shape=()) -> BatteryState:
    """A full pack (``soc0``), every leaf of shape ``batch_shape``."""
    it = jnp.broadcast_to((1.0 - m.soc0 / 100.0) * m.q, batch_shape)
    zero = jnp.zeros_like(it)
    return BatteryState(it, zero, zero, voltage(m, it, zero, zero), jnp.zeros(batch_shape, bool))


def advance(s: BatteryState, current, m: BatteryModel, dt) -> BatteryState:
    """One Euler step of ``dt`` [s] drawing ``current`` [A]."""
    it, it_c = numerics.kahan_add(s.it, s.it_c, current * dt / 3600.0)
    i_filt = s.i_filt + dt / m.tau * (current - s.i_filt)
    v = voltage(m, it, i_filt, current)
    empty = s.empty | (v <= m.v_cutoff) | (it >= _IT_MAX * m.q)
    return BatteryState(it, it_c, i_filt, v, empty)


def power_current(s: BatteryState, power, m: BatteryModel):
    """The current [A] that delivers rotor ``power`` [W] at the previous step's voltage."""
    return power / (m.kappa * jnp.maximum(s.voltage, m.v_cutoff))


class BatteryInputs(NamedTuple):
    power: jax.Array  # (*batch) rotor power drawn over the step [W]


def step(s: BatteryState, inputs: BatteryInputs, m: BatteryModel, config: SimConfig):
    """One closed-loop step drawing ``inputs.power``: ``(next_state, current [A])``."""
    current = power_current(s, inputs.power, m)
    return advance(s, current, m, config.dt), current


#: Steps of :func:`endurance`'s discharge, equal in charge, from a full pack to 0.999 Q.
ENDURANCE_STEPS = 256


def _draw(m: BatteryModel, it, i_filt, p_cell):
    """Current and terminal voltage at charge ``it`` and filtered current ``i_filt`` on a
    draw of ``p_cell`` = P / kappa [W]: V = c - R I with c = :func:`voltage`'s other terms
    and V I = p_cell, so I = 2 p_cell / (c + sqrt(c^2 - 4 R p_cell)) (the smaller root:
    the current's own voltage, no step's lag). Where the pack cannot deliver that power
    (no real root) the voltage is -1: below any cut-off."""
    c = voltage(m, it, i_filt, 0.0)
    disc = c * c - 4.0 * m.r * p_cell
    current = 2.0 * p_cell / (c + jnp.sqrt(jnp.maximum(disc, 0.0)))
    return current, jnp.where(disc >= 0, p_cell / current, -1.0)


def endurance(m: BatteryModel, power, valid: Any = True, max_hours=48.0):
    """Seconds from :func:`init` to the cut-off at constant rotor ``power`` [W].

    The discharge in steps of charge instead of time: :data:`ENDURANCE_STEPS` equal steps
    from a full pack to 0.999 Q. At each, the current that delivers the power at its own
    voltage (:func:`_draw`); the step then lasts 3600 d(it) / I, over which the current
    filter moves exactly as it does under a constant current (i* -> I + (i* - I)
    e^(-dt / tau)). The cut-off is interpolated between the two steps around it. A
    discharge's current varies little with its charge, so 256 such steps agree to 0.1 %
    with Euler steps of 0.25 s in time (tests/test_battery_datasheet.py), whether it
    lasts minutes or hours. Every flight's number is its own and costs the same whatever
    its endurance: no loop runs until a batch's longest discharge ends and nothing is
    reduced over the batch, so a sharded sweep's devices never wait on one another
    (docs/performance.md#endurance).

    Capped at ``max_hours``. NaN where ``valid`` is False or the power is not positive (a
    diverged flight has no meaningful mean power). Not differentiable: the power goes
    through ``stop_gradient``.
    """
    power = jax.lax.stop_gradient(power)
    ok = valid & (power > 0) & jnp.isfinite(power)
    p_cell = jnp.where(ok, power, 1.0) / m.kappa
    full = init(m, jnp.shape(power))
    d_it = (_IT_MAX * m.q - full.it) / ENDURANCE_STEPS

    def step(j, c):
        t, i_filt, v, end = c
        it = full.it + j.astype(d_it.dtype) * d_it
        current, v_next = _draw(m, it + d_it, i_filt, p_cell)
        dt = 3600.0 * d_it / current
        crossed = jnp.isnan(end) & (v_next <= m.v_cutoff)
        end = jnp.where(crossed, t + dt * (v - m.v_cutoff) / jnp.maximum(v - v_next, 1e-30), end)
        i_filt = current + (i_filt - current) * jnp.exp(-dt / m.tau)
        return t + dt, i_filt, v_next, end

    _, v0 = _draw(m, full.it, full.i_filt, p_cell)
    nan = jnp.full(jnp.shape(power), jnp.nan, full.it.dtype)
    start = (jnp.zeros_like(nan), full.i_filt, v0, jnp.where(v0 <= m.v_cutoff, 0.0, nan))
    t, _, _, end = jax.lax.fori_loop(0, ENDURANCE_STEPS, step, start)
    seconds = jnp.where(jnp.isnan(end), t, end)  # no cut-off before 0.999 Q: the charge's end
    return jnp.where(ok, jnp.minimum(seconds, max_hours * 3600.0), jnp.nan)


#: Per-cell bounds of the datasheet points (low, high, unit): wide enough for any cell of the
#: chemistries the Shepherd model describes, tight enough that a typo (a capacity in mAh
#: given as Ah a thousand times over) is refused rather than flown into NaN.
CELL_BOUNDS = {
    "v_full": (0.5, 10.0, "V"), "v_exp": (0.5, 10.0, "V"), "v_nom": (0.5, 10.0, "V"),
    "v_cutoff": (0.1, 10.0, "V"), "q": (1e-3, 1000.0, "Ah"), "q_nom": (1e-3, 1000.0, "Ah"),
    "q_exp": (1e-4, 1000.0, "Ah"), "r": (0.0, 10.0, "ohm"), "i_typ": (1e-3, 1000.0, "A"),
}  # fmt: skip


def _check_order(f: dict, names: tuple, what: str, source: str):
    """``f[names[0]] > f[names[1]] > ...``; the first point out of order is named."""
    for hi, lo in zip(names, names[1:], strict=False):
        if not f[hi] > f[lo]:
            got = ", ".join(f"{n} = {f[n]:g}" for n in names)
            fail(f"{source}.{lo}", f[lo], f"{what} ordered {' > '.join(names)}, so {lo} "
                 f"below {hi} (got {got})")  # fmt: skip


def check_battery(bp: BatteryParams, extraction="matlab", source="battery"):
    """A cell's datasheet points in the order a discharge curve has them, a pack of whole
    cells, and points from which the extraction gives a positive polarisation K. Raises
    :class:`~quadjax._base.validation.ValidationError` naming ``source.field``."""
    for name in ("v_full", "v_exp", "v_nom", "v_cutoff", "q", "q_nom", "q_exp", "i_typ", "tau"):
        check_positive(f"{source}.{name}", getattr(bp, name))
    for name, (lo, hi, _unit) in CELL_BOUNDS.items():  # a cell that exists, in float32 too
        check_range(f"{source}.{name}", getattr(bp, name), lo, hi, hi_open=False)
    check_range(f"{source}.kappa", bp.kappa, 0.0, 1.0, lo_open=True, hi_open=False)
    check_range(f"{source}.soc0", bp.soc0, 0.0, 100.0, lo_open=True, hi_open=False)
    for name in ("series", "parallel"):
        n = check_positive(f"{source}.{name}", getattr(bp, name))
        if n.shape != () or float(n) != int(n) or not 1 <= n <= 1000:
            fail(f"{source}.{name}", getattr(bp, name), "a whole number of cells in [1, 1000]")
    f = {name: float(getattr(bp, name)) for name in bp._fields}
    _check_order(f, ("v_full", "v_exp", "v_nom", "v_cutoff"), "voltages", source)
    _check_order(f, ("q", "q_nom", "q_exp"), "charges", source)
    choice = check_choice("battery_extraction", extraction, BatteryExtraction)
    k = float(extract(pack(BatteryParams(**f)), BatteryExtraction(choice))[1])
    if not (math.isfinite(k) and k > 0):
        fail(f"{source}.v_nom", bp.v_nom, f"datasheet points from which the {choice.value} "
             f"extraction gives a positive polarisation constant K (got K = {k:.4g} V/Ah)")  # fmt: skip
