"""Stand-alone discharges of a battery pack at constant current or power, to a step count or to
the cut-off (``quadjax battery``), on the model of :mod:`quadjax.models.battery`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.compiling import jit
from quadjax._base.validation import check_range, fail
from quadjax.models.battery import (
    BatteryModel,
    advance,
    check_battery,
    derive,
    init,
    power_current,
    soc,
    voltage,
)
from quadjax.params import BatteryExtraction, BatteryParams


def discharge(m: BatteryModel, n_steps: int, dt, *, current=None, power=None):
    """Constant-current or constant-power discharge from :func:`init` for ``n_steps``.

    Returns arrays ``(t, voltage, soc, current, empty)`` of ``n_steps + 1`` instants, the
    first at t = 0 (terminal voltage under the load, before any charge is drawn; at
    I_typ this is V_full for the ``matlab`` extraction); the first instant at which
    ``empty`` is set is the cut-off. Exactly one of ``current`` [A] or ``power`` [W] (at
    the rotors, so the pack delivers ``power / kappa``) is given.
    """
    if (current is None) == (power is None):
        raise TypeError("give exactly one of current= or power=")

    def body(s, k):
        i = power_current(s, power, m) if power is not None else current
        assert i is not None  # one of the two, checked above
        i = jnp.where(s.empty, 0.0, i)  # an empty pack delivers nothing more
        s2 = advance(s, jnp.asarray(i, m.q.dtype), m, dt)
        s2 = jax.tree_util.tree_map(lambda new, old: jnp.where(s.empty, old, new), s2, s)
        t = (k + 1).astype(m.q.dtype) * dt
        return s2, (t, s2.voltage, soc(m, s2.it), jnp.asarray(i, m.q.dtype), s2.empty)

    s0 = init(m)
    i0 = jnp.asarray(current if power is None else power_current(s0, power, m), m.q.dtype)
    v0 = voltage(m, s0.it, jnp.zeros_like(i0), i0)
    first = (jnp.zeros((), m.q.dtype), v0, soc(m, s0.it), i0, s0.empty)
    _, out = jax.lax.scan(body, s0, jnp.arange(n_steps))
    return tuple(jnp.concatenate([x0[None], xs]) for x0, xs in zip(first, out, strict=True))


_discharge_jit = jit(discharge, static_argnames=("n_steps",))


def discharge_to_cutoff(
    bp: BatteryParams,
    *,
    current=None,
    power=None,
    extraction=BatteryExtraction.MATLAB,
    dt: float = 1.0,
    max_hours: float = 48.0,
) -> dict:
    """Discharge a fresh pack at constant ``current`` [A] or rotor ``power`` [W] to its
    cut-off (the battery alone, no flight). Returns numpy arrays ``t, voltage, soc,
    current`` up to the cut-off, ``time_to_cutoff_s`` (interpolated between the two steps
    around the crossing; None if ``max_hours`` ran out first) and the electric energy the
    pack delivered, ``energy_wh`` = integral of V I dt. Bad input raises
    :class:`~quadjax._base.validation.ValidationError` naming the field."""
    if (current is None) == (power is None):
        fail("current", current, "exactly one of current or power")
    if current is not None:
        check_range("current", current, 0.0, 1e4, lo_open=True)
    else:
        check_range("power", power, 0.0, 1e6, lo_open=True)
    dt = check_range("dt", dt, 1e-3, 60.0, hi_open=False)
    max_hours = check_range("max_hours", max_hours, 0.0, 1000.0, lo_open=True, hi_open=False)
    check_battery(bp, extraction)
    dtype = jnp.result_type(float)
    bpa = BatteryParams(*(jnp.asarray(x, dtype) for x in bp))
    m = derive(bpa, extraction)
    n = int(np.ceil(max_hours * 3600.0 / dt))
    kw = {"current": None if current is None else jnp.asarray(current, dtype),
          "power": None if power is None else jnp.asarray(power, dtype)}  # fmt: skip
    t, v, s, i, empty = (np.asarray(x, np.float64) for x in _discharge_jit(m, n, dt, **kw))
    empty = empty > 0.5
    reached = bool(empty.any())
    k = int(np.argmax(empty)) if reached else len(t) - 1
    t_cut = None
    if reached and k > 0:
        vc = float(m.v_cutoff)
        if v[k] <= vc < v[k - 1]:  # the voltage crossed the cut-off within step k
            t_cut = float(t[k - 1] + (v[k - 1] - vc) / (v[k - 1] - v[k]) * (t[k] - t[k - 1]))
        else:  # the charge ran out first
            t_cut = float(t[k])
    elif reached:
        t_cut = 0.0
    sl = slice(0, k + 1)
    energy_wh = float(np.sum(v[sl][1:] * i[sl][1:]) * dt / 3600.0)
    return {
        "t": t[sl], "voltage": v[sl], "soc": s[sl], "current": i[sl],
        "time_to_cutoff_s": t_cut, "reached_cutoff": reached, "energy_wh": energy_wh,
        "v_cutoff": float(m.v_cutoff), "model": {f: float(x) for f, x in m._asdict().items()},
    }  # fmt: skip
