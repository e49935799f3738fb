"""Checks of user input, run in Python before anything is compiled.

Every error is a :class:`ValidationError` (a ``ValueError``) whose message names the
field, the value and the accepted range.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from quadjax import battery
from quadjax import params as _p


class ValidationError(ValueError):
    """Bad user input: the message names the field, the value and the accepted range."""


def _fail(field, value, accepted):
    raise ValidationError(f"{field} = {value!r} is invalid: expected {accepted}")


def check_finite(field, value):
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        _fail(field, value, "finite numbers")
    return arr


def check_positive(field, value):
    try:
        arr = check_finite(field, value)
    except (TypeError, ValueError) as e:
        if isinstance(e, ValidationError):
            raise
        _fail(field, value, "a positive number")
    if not np.all(arr > 0):
        _fail(field, value, "a positive number (> 0)")
    return arr


def check_range(field, value, lo, hi, lo_open=False, hi_open=True):
    try:
        v = float(value)
    except (TypeError, ValueError):
        _fail(field, value, "a number")
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        _fail(field, value, f"a number in {lb}{lo}, {hi}{rb}")
    return v


def check_count(field, value):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        _fail(field, value, "a positive integer (>= 1)")
    return int(value)


def check_scenario(number):
    from quadjax.scenarios import SCENARIOS

    if isinstance(number, bool) or number not in SCENARIOS:
        _fail("scenario", number, f"one of {', '.join(map(str, SCENARIOS))}")
    return int(number)


def check_wind(wp):
    for name in ("l_u", "l_v", "l_w", "sigma_u", "sigma_v", "sigma_w", "airspeed"):
        check_positive(f"wind.{name}", getattr(wp, name))
    check_range("wind.scale", wp.scale, 0.0, math.inf)
    check_range("wind.k_w", wp.k_w, 0.0, math.inf)


# gains that must be > 0 and those that may be 0
_STRICT_GAINS = ("c1", "c2", "iota", "k1", "k2")
_NONNEG_GAINS = ("gamma", "sigma1", "eta", "sigma2")
_PHYS_FIELDS = ("m", "l", "ix", "iy", "iz", "ir", "b", "d", "g", "f_max")


def check_gains(gains, source="gains"):
    for name in _STRICT_GAINS + _NONNEG_GAINS:
        arr = np.asarray(getattr(gains, name), dtype=float)
        if arr.shape != (6,):
            _fail(f"{source}.{name}", arr.tolist(), "an array of 6 (phi, theta, psi, z, x, y)")
        if not np.all(np.isfinite(arr)):
            _fail(f"{source}.{name}", arr.tolist(), "finite numbers")
        if name in _STRICT_GAINS and not np.all(arr > 0):
            _fail(f"{source}.{name}", arr.tolist(), "positive numbers (> 0)")
        if name in _NONNEG_GAINS and not np.all(arr >= 0):
            _fail(f"{source}.{name}", arr.tolist(), "non-negative numbers (>= 0)")


def check_phys(p, source="plant"):
    for name in _PHYS_FIELDS:
        check_positive(f"{source}.{name}", getattr(p, name))


def check_battery(bp, extraction="matlab", source="battery"):
    """A cell's datasheet points in the order a discharge curve has them, a pack layout of
    whole cells, and points from which the extraction gives a positive polarisation K."""
    for name in ("v_full", "v_exp", "v_nom", "v_cutoff", "q", "q_nom", "q_exp", "i_typ", "tau"):
        check_positive(f"{source}.{name}", getattr(bp, name))
    check_range(f"{source}.r", bp.r, 0.0, math.inf)
    check_range(f"{source}.kappa", bp.kappa, 0.0, 1.0, lo_open=True, hi_open=False)
    check_range(f"{source}.soc0", bp.soc0, 0.0, 100.0, lo_open=True, hi_open=False)
    for name in ("series", "parallel"):
        v = check_positive(f"{source}.{name}", getattr(bp, name))
        if v.shape != () or float(v) != int(v) or not 1 <= v <= 1000:
            _fail(f"{source}.{name}", getattr(bp, name), "a whole number of cells in [1, 1000]")
    if not bp.v_full > bp.v_exp > bp.v_nom > bp.v_cutoff:
        _fail(
            f"{source}.v_exp",
            bp.v_exp,
            f"voltages ordered v_full > v_exp > v_nom > v_cutoff (got {bp.v_full}, {bp.v_exp}, "
            f"{bp.v_nom}, {bp.v_cutoff})",
        )
    if not bp.q > bp.q_nom > bp.q_exp:
        _fail(
            f"{source}.q_nom",
            bp.q_nom,
            f"charges ordered q > q_nom > q_exp (got {bp.q}, {bp.q_nom}, {bp.q_exp})",
        )
    choice = check_choice("battery_extraction", extraction, _p.BatteryExtraction)
    pk = battery.pack(bp._replace(**{f: float(getattr(bp, f)) for f in bp._fields}))
    k = float(battery.extract(pk, choice)[1])
    if not (math.isfinite(k) and k > 0):
        _fail(
            f"{source}.v_nom",
            bp.v_nom,
            f"datasheet points from which the {extraction!s} extraction gives a positive "
            f"polarisation constant K (got K = {k:.4g} V/Ah: v_nom is too close to v_full - "
            "(v_full - v_exp), or r * i_typ is too large)",
        )


def check_choice(field, value, choices: type[enum.Enum]):
    """``value`` as a member of the string enum ``choices`` (it may be given as its value)."""
    try:
        return choices(value)
    except ValueError:
        _fail(field, value, f"one of {', '.join(repr(c.value) for c in choices)}")


_CONFIG_CHOICES = {
    "integrator": "Integrator",
    "saturation": "Saturation",
    "ref_derivative": "RefDerivative",
    "coupling": "GustCoupling",
    "observer_xy": "ObserverXY",
    "battery_extraction": "BatteryExtraction",
}


def check_config(cfg):
    """Validate a :class:`~quadjax.params.SimConfig`; returns it with its choices as enums."""
    cfg = cfg.replace(
        **{f: check_choice(f, getattr(cfg, f), getattr(_p, e)) for f, e in _CONFIG_CHOICES.items()}
    )
    check_range("dt", cfg.dt, 1e-6, 0.02, hi_open=False)
    check_range("duration", cfg.duration, 0.0, 1e6, lo_open=True, hi_open=False)
    if cfg.duration < cfg.dt:
        _fail("duration", cfg.duration, f"at least one step (>= dt = {cfg.dt})")
    if (
        isinstance(cfg.record_every, bool)
        or not isinstance(cfg.record_every, int)
        or cfg.record_every < 0
    ):
        _fail("record_every", cfg.record_every, "a non-negative integer")
    check_range("t_transient", cfg.t_transient, 0.0, math.inf)
    check_positive("smooth_sharpness", cfg.smooth_sharpness)
    check_positive("filter_wn", cfg.filter_wn)
    check_positive("divergence_bound", cfg.divergence_bound)
    check_range("max_tilt", cfg.max_tilt, 0.0, math.pi, lo_open=True, hi_open=False)
    check_positive("filter_zeta", cfg.filter_zeta)
    if cfg.reference_period is not None:
        check_positive("reference_period", cfg.reference_period)
    return cfg


def check_params(params, config=None):
    """Validate a whole :class:`~quadjax.params.Params` (concrete values)."""
    check_phys(params.plant, "plant")
    check_phys(params.nominal, "nominal")
    check_gains(params.gains)
    check_wind(params.wind)
    extraction = "matlab" if config is None else config.battery_extraction
    check_battery(params.battery, extraction)
    for name in ("x1", "x2", "x1hat", "x2hat"):
        arr = np.asarray(getattr(params.init, name), dtype=float)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            _fail(f"init.{name}", arr.tolist(), "6 finite numbers (phi, theta, psi, z, x, y)")


def check_seed(seed, field="seed"):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        _fail(field, seed, f"an integer in [0, {2**31 - 1}]")
    return int(seed)
