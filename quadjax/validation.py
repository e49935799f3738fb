"""Checks of user input, run in Python before anything is compiled.

Every error is a :class:`ValidationError` (a ``ValueError``) whose message names the
field, the value and the accepted range.
"""

from __future__ import annotations

import enum
import math

import numpy as np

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


def check_battery(bp):
    for name in ("v_nom", "q", "tau", "kappa", "v_cutoff", "q_nom_ratio", "q_exp_ratio"):
        check_positive(f"battery.{name}", getattr(bp, name))
    check_range("battery.kappa", bp.kappa, 0.0, 1.0, lo_open=True, hi_open=False)
    check_range("battery.soc0", bp.soc0, 0.0, 100.0, lo_open=True, hi_open=False)
    check_range("battery.q_nom_ratio", bp.q_nom_ratio, 0.0, 1.0, lo_open=True)
    if not bp.v_full_ratio > bp.v_exp_ratio > 1.0:
        _fail("battery.v_full_ratio", bp.v_full_ratio, "v_full_ratio > v_exp_ratio > 1")
    if not bp.v_cutoff < bp.v_nom:
        _fail("battery.v_cutoff", bp.v_cutoff, f"a voltage below v_nom = {bp.v_nom}")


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


def check_params(params):
    """Validate a whole :class:`~quadjax.params.Params` (concrete values)."""
    check_phys(params.plant, "plant")
    check_phys(params.nominal, "nominal")
    check_gains(params.gains)
    check_wind(params.wind)
    check_battery(params.battery)
    for name in ("x1", "x2", "x1hat", "x2hat"):
        arr = np.asarray(getattr(params.init, name), dtype=float)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            _fail(f"init.{name}", arr.tolist(), "6 finite numbers (phi, theta, psi, z, x, y)")


def check_seed(seed, field="seed"):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        _fail(field, seed, f"an integer in [0, {2**31 - 1}]")
    return int(seed)
