"""Checks of user input, run in Python before anything is compiled.

Every error is a :class:`ValidationError` (a ``ValueError``) whose message names the
field, the value and the accepted range.
"""

from __future__ import annotations

import math

import numpy as np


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
