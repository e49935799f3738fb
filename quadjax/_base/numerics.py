"""Numerical helpers of the traced core: sums written as adds, compensated sums, and the
array module of a value (jax.numpy or NumPy)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*xs):
    """jax.numpy where any leaf of ``xs`` is a JAX array (traced ones included), NumPy for
    the rest (floats, NumPy arrays, pandas columns): one formula serves the traced core
    and the host, which then computes without a dispatch (and, on a cold cache, a
    compilation) per operation."""
    return jnp if any(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(xs)) else np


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
