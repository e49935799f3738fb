r"""Sine, cosine and arctangent written in arithmetic that XLA's CPU loops vectorise.

Why: XLA on CPU lowers ``jnp.sin``, ``jnp.cos`` and ``jnp.arctan`` to scalar calls of the C
library, one element at a time (measured on this project's 2-core Xeon: about 14 cycles per
element for a sine and 35 for an arctangent, against under 2 for a multiply-add), and the
loop that holds one cannot be vectorised. The closed-loop step evaluates about fifteen
sines and cosines and two arctangents per flight, which made them about half of a step's
time (``benchmarks/profile_step.py``, docs/performance.md#vecmath). The same functions written as range
reductions and polynomials are plain multiply-adds, compares and selects, which XLA fuses
and vectorises like the rest of the step.

Only these three: written the same way, the exponential and the hyperbolic tangent of the
fuzzy memberships and the robust term measured no faster in the whole step (XLA then
copies the cheap polynomial into each consumer instead of computing it once).

The algorithms are Cephes' (S. L. Moshier, *Methods and Programs for Mathematical
Functions*, 1989), with one coefficient set per precision:

- :func:`sincos`: :math:`x = n\,\pi/2 + r`, :math:`|r| \le \pi/4`, with :math:`\pi/2` in
  three parts (Cody and Waite) so that :math:`r` is exact to the working precision for
  :math:`|x|` up to about :math:`5\cdot10^4` (float32) or :math:`1.6\cdot10^6` (float64),
  and NaN beyond (never a wrong number); minimax polynomials of :math:`r` for the sine and
  the cosine, and the quadrant :math:`n \bmod 4` picks and signs them.
- :func:`arctan`: :math:`\arctan x = \pi/2 + \arctan(-1/x)` above :math:`\tan(3\pi/8)`,
  :math:`\pi/4 + \arctan((x-1)/(x+1))` above :math:`\tan(\pi/8)` (float32) or 0.66
  (float64), then a polynomial (float32) or a rational function (float64); odd.

Both are within a few units in the last place of the correctly rounded values (tested
against NumPy in float64 and float32 over wide ranges, with NaN and infinities; the
arctangent keeps the sign of zero), and their derivatives are the exact ones
(:math:`\cos`, :math:`-\sin`, :math:`1/(1+x^2)`) through ``jax.custom_jvp``, so gradients
never differentiate a polynomial or a branch. They serve every backend (one code path);
their cost on a GPU has not been measured.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadjax._base.layout import select

__all__ = ["arctan", "cos", "sin", "sincos"]

# pi/2 in three parts: the first two have trailing zero bits, so n * part is exact
_PIO2 = {
    "float32": (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8),
    "float64": (1.57079632673412561417e00, 6.07710050630396597660e-11,
                2.02226624879595063154e-21),
}  # fmt: skip
# the largest quadrant count whose product with the first part is exact
_N_MAX = {"float32": 2.0**15, "float64": 2.0**20}
# sin r = r + r z P(z), cos r = 1 - z/2 + z^2 Q(z), z = r^2, |r| <= pi/4 (highest power first)
_SIN = {
    "float32": (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1),
    "float64": (1.58962301576546568060e-10, -2.50507477628578072866e-8,
                2.75573136213857245213e-6, -1.98412698295895385996e-4,
                8.33333333332211858878e-3, -1.66666666666666307295e-1),
}  # fmt: skip
_COS = {
    "float32": (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2),
    "float64": (-1.13585365213876817300e-11, 2.08757008419747316778e-9,
                -2.75573141792967388112e-7, 2.48015872888517045348e-5,
                -1.38888888888730564116e-3, 4.16666666666665929218e-2),
}  # fmt: skip
# arctan on the reduced range: float32 polynomial, float64 rational P(z)/Q(z) (Q monic)
_ATAN_F32 = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1,
           -7.500855792314704667340e1, -1.228866684490136173410e2,
           -6.485021904942025371773e1)  # fmt: skip
_ATAN_Q = (1.0, 2.485846490142306297962e1, 1.650270098316988542046e2,
           4.328810604912902668951e2, 4.853903996359136964868e2,
           1.945506571482613964425e2)  # fmt: skip
_TAN_3PI_8 = 2.41421356237309504880
_PIO2_LOW = 6.123233995736765886130e-17  # pi/2 - fl64(pi/2)


def _working(x):
    """``(kind, x in its working precision)``: float64's coefficients for float64,
    float32's otherwise (half precisions compute in float32)."""
    if x.dtype == jnp.float64:
        return "float64", x
    return "float32", x.astype(jnp.float32)


def _poly(z, coefs):
    """Horner's rule, highest power first."""
    acc = jnp.full_like(z, coefs[0])
    for c in coefs[1:]:
        acc = acc * z + c
    return acc


def _as_float(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _sincos(x):
    kind, work = _working(x)
    p1, p2, p3 = _PIO2[kind]
    n = jnp.round(work * (2.0 / jnp.pi))  # nearest, ties to even
    r = ((work - n * p1) - n * p2) - n * p3
    z = r * r
    s = r + r * z * _poly(z, _SIN[kind])
    c = 1.0 - 0.5 * z + z * z * _poly(z, _COS[kind])
    # the quadrant: n mod 4; beyond the reduction's range (and for NaN or infinite x) NaN
    inside = jnp.abs(n) <= _N_MAX[kind]
    q = select(inside, n, 0.0).astype(jnp.int32)
    swap = (q & 1) == 1
    sin_x = select(swap, c, s)
    cos_x = select(swap, s, c)
    sin_x = select((q & 2) == 2, -sin_x, sin_x)
    cos_x = select(((q + 1) & 2) == 2, -cos_x, cos_x)
    sin_x, cos_x = (select(inside, v, jnp.nan).astype(x.dtype) for v in (sin_x, cos_x))
    return sin_x, cos_x


@jax.custom_jvp
def _sincos_jvp(x):
    return _sincos(x)


@_sincos_jvp.defjvp
def _sincos_rule(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos_jvp(x)
    return (s, c), (c * dx, -s * dx)


def sincos(x):
    """``(sin x, cos x)`` elementwise, from one range reduction."""
    return _sincos_jvp(_as_float(x))


def sin(x):
    """Elementwise sine (see :func:`sincos`)."""
    return sincos(x)[0]


def cos(x):
    """Elementwise cosine (see :func:`sincos`)."""
    return sincos(x)[1]


@jax.custom_jvp
def _arctan(x):
    kind, work = _working(x)
    a = jnp.abs(work)
    big = a > _TAN_3PI_8
    mid = ~big & (a > (0.66 if kind == "float64" else 0.4142135623730950))
    # the unused branches may divide by zero; where keeps them out of the result
    red = select(big, -1.0 / a, select(mid, (a - 1.0) / (a + 1.0), a))
    z = red * red
    if kind == "float64":
        y = red + red * (z * _poly(z, _ATAN_P) / _poly(z, _ATAN_Q))
        y = y + jnp.where(big, _PIO2_LOW, jnp.where(mid, 0.5 * _PIO2_LOW, 0.0))
    else:
        y = red + red * z * _poly(z, _ATAN_F32)
    y = y + jnp.where(big, jnp.pi / 2, jnp.where(mid, jnp.pi / 4, 0.0))
    return jnp.copysign(y, work).astype(x.dtype)


@_arctan.defjvp
def _arctan_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _arctan(x), dx / (1.0 + x * x)


def arctan(x):
    """Elementwise arctangent, in (-pi/2, pi/2)."""
    return _arctan(_as_float(x))
