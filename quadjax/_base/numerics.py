"""Numerical helpers of the traced core: sums written as adds, and compensated sums."""

from __future__ import annotations

import math


def sum0(x):
    """Sum over the leading (component) axis, written as adds (no reduction kernel)."""
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out + x[i]
    return out


def kahan_add(total, comp, x):
    """``total + x`` with the rounding error carried in ``comp`` (Kahan summation).

    A step's charge (I dt / 3600, about 1e-7 Ah at 1 ms) is about one float32 ulp of a
    drained charge near 1 Ah: plain float32 sums lose a sixth of it, and a 2.7 h flight to
    the cut-off came out 6 % long. Compensated, the float32 sum matches float64 to 1e-6."""
    y = x - comp
    t = total + y
    return t, (t - total) - y


def finite_or_none(x):
    """A float for JSON: None where ``x`` is None or not finite (JSON has no inf or NaN;
    the result beside it says why, such as a divergence flag)."""
    return float(x) if x is not None and math.isfinite(float(x)) else None
