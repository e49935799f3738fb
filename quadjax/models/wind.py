r"""Dryden wind gust (paper Eqs 8-12, docs/modelling.md §4): MIL-F-8785C forming filters, exact discretisation.

Forming filters, airspeed :math:`V`, :math:`T = L/V`:

.. math::
    H_u(s) = \sigma_u\sqrt{\tfrac{2L_u}{\pi V}}\frac{1}{1 + T_u s},\qquad
    H_{v,w}(s) = \sigma\sqrt{\tfrac{L}{\pi V}}\frac{1 + \sqrt3\,T s}{(1 + T s)^2}

Variance trap (docs/modelling.md §4): driven by unit-intensity white noise these give variance
:math:`\sigma^2/\pi`. We drive them with two-sided intensity :math:`q = \pi`, so that the
one-sided spectrum is exactly :math:`\Phi(\omega) = |H(j\omega)|^2` of the standard and the
variance is :math:`\sigma^2`.

Each filter is realised as :math:`(A, B, C)`, stacked block-diagonally into a 5-state
system (u: 1 state, v: 2, w: 2). Exact discretisation, in closed form filter by filter
(:func:`discretise`): :math:`A_d = e^{A\,dt}`,
:math:`Q_d = \int_0^{dt} e^{At} B q B^\top e^{A^\top t} dt`, and
:math:`x_{k+1} = A_d x_k + \mathrm{chol}(Q_d)\,n_k`, :math:`n_k \sim N(0, I)`. The initial
state is drawn from the stationary covariance :math:`P = A_d P A_d^\top + Q_d`, so there is
no start-up transient. Axes: (u, v, w) map to (x, y, z).

Randomness: a trajectory's gust is a pure function of its key. The initial state uses
``jax.random.normal(fold_in(key, 0), (5,))``; the five normals of step k are
:func:`quadjax._base.rng.counter_normals` of the noise key ``fold_in(key, 1)`` at counter k (the
Threefry hash of the counter pairs (k, 0), (k, 1), (k, 2), all six output words used). So a
gust does not depend on how many steps are recorded or how runs are batched, and
:func:`dryden_gust` gives the same numbers as a sweep. Why this stream:
``normal(fold_in(noise_key, k), (5,))`` would cost six hashes per step (a fold-in, then
one per 32-bit word) against three here, half a step of scenario 1 in scenario 2's gust
draws (docs/performance.md#draws); its statistics would be the same (the variance,
spectrum and autocorrelation tests), its realisations not. The rollout draws the noise of a
whole block of steps at once (:func:`block_noise`), outside the step's loop.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax._base import rng
from quadjax._base.compiling import jit
from quadjax._base.validation import check_count, check_positive, check_range
from quadjax.params import SimConfig, WindParams


def check_wind(wp: WindParams):
    """Lengths, intensities and airspeed positive; scale and coupling non-negative."""
    for name in ("l_u", "l_v", "l_w", "sigma_u", "sigma_v", "sigma_w", "airspeed"):
        check_positive(f"wind.{name}", getattr(wp, name))
    check_range("wind.scale", wp.scale, 0.0, math.inf)
    check_range("wind.k_w", wp.k_w, 0.0, math.inf)


N_STATES = 5
FEET = 0.3048  # [m]


class WindModel(NamedTuple):
    """Discretised gust filter for one dt (traced, derived from :class:`WindParams`)."""

    a_d: jax.Array  # (5, 5) state transition
    noise_chol: jax.Array  # (5, 5) Cholesky factor of Q_d
    stationary_chol: jax.Array  # (5, 5) Cholesky factor of the stationary covariance
    c: jax.Array  # (3, 5) output map to gust (x, y, z) [m/s], gust scale included


def _filters(wp: WindParams, dtype):
    """Each forming filter's pole p = V / L [1/s] and gain k (the printed one, unit gust
    scale): u first, then v and w."""
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    v = f(wp.airspeed)
    ku = f(wp.sigma_u) * jnp.sqrt(2 * f(wp.l_u) / (math.pi * v))
    lateral = [(v / f(ln), f(sg) * jnp.sqrt(f(ln) / (math.pi * v)))
               for ln, sg in ((wp.l_v, wp.sigma_v), (wp.l_w, wp.sigma_w))]  # fmt: skip
    return [(v / f(wp.l_u), ku)] + lateral


def _matrix(rows) -> jax.Array:
    """The array of a list of rows of scalar entries."""
    return jnp.stack([jnp.stack(r) for r in rows])


def _output_map(filters) -> list:
    """C (3, 5) as rows of entries: u reads ``k p x0``; v and w read ``k p^2 x_i + k sqrt(3)
    p x_{i+1}`` (the numerators ``k`` and ``k (1 + sqrt(3) T s)`` over ``T``'s powers)."""
    (pu, ku), *lateral = filters
    zero = jnp.zeros((), pu.dtype)
    rows = [[ku * pu] + [zero] * 4]
    for axis, (p, k) in enumerate(lateral, 1):
        row = [zero] * N_STATES
        row[2 * axis - 1], row[2 * axis] = k * p**2, k * math.sqrt(3) * p
        rows.append(row)
    return rows


def continuous_system(wp: WindParams, dtype=None):
    """Continuous (A (5,5), B (5,3), C (3,5)) of the three forming filters (unit gust scale):
    u is ``dx0 = -p x0 + n``, v and w the critically damped pair ``dx_i = x_{i+1}``,
    ``dx_{i+1} = -p^2 x_i - 2 p x_{i+1} + n``."""
    filters = _filters(wp, dtype or jnp.result_type(float))
    dt_ = filters[0][0].dtype
    a = jnp.zeros((N_STATES, N_STATES), dt_).at[0, 0].set(-filters[0][0])
    b = jnp.zeros((N_STATES, 3), dt_).at[0, 0].set(1.0)
    for axis, (p, _) in enumerate(filters[1:], 1):
        i = 2 * axis - 1  # states 1-2 (v) and 3-4 (w)
        a = a.at[i, i + 1].set(1.0).at[i + 1, i].set(-(p**2)).at[i + 1, i + 1].set(-2 * p)
        b = b.at[i + 1, axis].set(1.0)
    return a, b, _matrix(_output_map(filters))


_SERIES_TERMS = 18  # the series' remainder at s = 1 is below 1 / 18! ~ 2e-16


def _moments(s):
    """``g_n(s) = int_0^1 u^n exp(-s u) du`` for n = 0, 1, 2 (s >= 0): the alternating
    series below s = 1, the recurrence ``g_n = (n g_{n-1} - exp(-s)) / s`` from ``g_0 =
    -expm1(-s) / s`` above (stable there: it amplifies errors by n / s <= 2). Each branch
    is evaluated on its own range only, so both are finite and so are their gradients."""
    small = s < 1
    x = jnp.minimum(s, 1.0)
    term, series = jnp.ones_like(x), [jnp.zeros_like(x)] * 3
    for k in range(_SERIES_TERMS):
        series = [g + term / (n + k + 1) for n, g in enumerate(series)]
        term = -term * x / (k + 1)
    y = jnp.maximum(s, 1.0)
    e = jnp.exp(-y)
    g0 = -jnp.expm1(-y) / y
    g1 = (g0 - e) / y
    g2 = (2 * g1 - e) / y
    return [jnp.where(small, a, b) for a, b in zip(series, (g0, g1, g2), strict=True)]


def discretise(wp: WindParams, dt, intensity=math.pi) -> WindModel:
    """The gust filter discretised exactly at step ``dt``; ``intensity`` is the noise's q.

    Closed form, filter by filter (the system is block diagonal). With ``s = 2 p dt``:

    - u: ``A_d = exp(-p dt)``, ``Q_d = q dt g0(s)``, stationary variance ``q / 2p``;
    - v, w: ``A_d = exp(-p dt) [[1 + p dt, dt], [-p^2 dt, 1 - p dt]]`` (the double pole's
      ``exp(At) = exp(-pt) (I + (A + pI) t)``), ``Q_d = q int_0^dt h h^T`` with ``h(t) =
      exp(-pt) (t, 1 - pt)``, that is ``q (dt^3 g2, dt^2 (g1 - s g2 / 2), dt (g0 - s g1 +
      s^2 g2 / 4))``, and the stationary covariance ``diag(q / 4p^3, q / 4p)``;

    in terms of :func:`_moments`. The 2 x 2 Cholesky factors are written out, the second
    pivot as ``q dt (g0 g2 - g1^2) / g2`` (Q_d's determinant over its first entry,
    positive by Cauchy-Schwarz), so that no difference of nearly equal numbers is taken:
    the factors are exact to rounding in float32 too, where each state's scale differs
    by up to the cube of a time constant. tests/test_wind.py holds them to Van Loan's
    matrix exponential and the Lyapunov equation (SciPy, float64).
    """
    filters = _filters(wp, jnp.result_type(float))
    q = jnp.asarray(intensity, filters[0][0].dtype)
    zero = jnp.zeros((), q.dtype)
    a_d, chol_q, chol_p = ([[zero] * N_STATES for _ in range(N_STATES)] for _ in range(3))
    p, _ = filters[0]
    g0, _, _ = _moments(2 * p * dt)
    a_d[0][0] = jnp.exp(-p * dt)
    chol_q[0][0] = jnp.sqrt(q * dt * g0)
    chol_p[0][0] = jnp.sqrt(q / (2 * p))
    for axis, (p, _) in enumerate(filters[1:], 1):
        i, j = 2 * axis - 1, 2 * axis
        s = 2 * p * dt
        g0, g1, g2 = _moments(s)
        decay = jnp.exp(-p * dt)
        a_d[i][i], a_d[i][j] = decay * (1 + p * dt), decay * dt
        a_d[j][i], a_d[j][j] = -decay * p**2 * dt, decay * (1 - p * dt)
        l11 = jnp.sqrt(q * dt**3 * g2)
        chol_q[i][i] = l11
        chol_q[j][i] = q * dt**2 * (g1 - s * g2 / 2) / l11
        chol_q[j][j] = jnp.sqrt(q * dt * (g0 * g2 - g1**2) / g2)
        chol_p[i][i], chol_p[j][j] = jnp.sqrt(q / (4 * p**3)), jnp.sqrt(q / (4 * p))
    c = jnp.asarray(wp.scale, q.dtype) * _matrix(_output_map(filters))
    return WindModel(_matrix(a_d), _matrix(chol_q), _matrix(chol_p), c)


def init(model: WindModel, key) -> jax.Array:
    """Initial filter state (5, *key.shape), drawn from the stationary distribution; ``key``
    is one trajectory's gust key or a batch of them."""
    return init_from_normals(model, rng.normal(rng.fold_in(key, 0), N_STATES, model.a_d.dtype))


def init_from_normals(model: WindModel, n) -> jax.Array:
    """The initial filter state ``L n`` (5, *batch) of unit normals ``n`` (5, *batch), ``L``
    the Cholesky factor of the stationary covariance."""
    return _matvec(model.stationary_chol, n, lower=True)


def noise_keys(key):
    """The trajectories' noise keys ``fold_in(key, 1)`` (batch shape ``key.shape``)."""
    return rng.fold_in(key, 1)


def block_noise(keys, k0, n: int, dtype=None):
    """The unit normals (n, 5, *batch) that drive steps ``k0 .. k0 + n - 1`` of the
    trajectories with noise keys ``keys`` (:func:`noise_keys`): step k's are
    ``counter_normals(noise_key, k, 5)`` (:func:`quadjax._base.rng.block_normals`)."""
    return rng.block_normals(keys, k0, n, N_STATES, dtype)


class WindInputs(NamedTuple):
    noise: jax.Array  # (5, *batch) the step's unit normals (block_noise)


def step(x, inputs: WindInputs, model: WindModel, config: SimConfig):
    """``(filter state after the step, gust velocity at its start (x, y, z) [m/s])``,
    (5, *batch) and (3, *batch), driven by the step's normals ``inputs.noise``. The step
    has the loop's common shape; its discretisation (``config.dt``) is already in
    ``model`` (:func:`discretise`)."""
    return _matvec(model.a_d, x) + _matvec(model.noise_chol, inputs.noise, lower=True), gust(
        x, model
    )


def gust(x, model: WindModel) -> jax.Array:
    """Gust velocity (x, y, z) [m/s] (3, *batch) of filter state ``x`` (5, *batch): axis a
    reads its own filter's states."""
    return jnp.stack([sum(model.c[a, j] * x[j] for j in _BLOCKS[a]) for a in range(3)])


# The filters are independent: the states of u (0), v (1, 2) and w (3, 4) form blocks, and
# A_d, chol(Q_d) and C have no entries across them (chol(Q_d) is lower triangular within
# each). The products below skip the zeros: 9 + 7 + 5 multiply-adds per step instead of
# 25 + 25 + 15 (a check in tests/test_wind.py holds them to the dense products).
_BLOCKS = ((0,), (1, 2), (3, 4))
_BLOCK_OF = (0, 1, 1, 2, 2)


def _matvec(m, x, lower: bool = False):
    """``m @ x`` for a block-diagonal (5, 5) ``m`` (lower triangular within blocks if
    ``lower``) and x (5, *batch), as elementwise multiply-adds: a dot_general of (5, 5) by
    (5, batch) becomes a separate library call per step on CPU, this fuses with the step."""
    rows = []
    for i in range(m.shape[0]):
        cols = [j for j in _BLOCKS[_BLOCK_OF[i]] if not lower or j <= i]
        rows.append(sum(m[i, j] * x[j] for j in cols))
    return jnp.stack(rows)


def dryden_gust(key, n_steps: int, dt: float, params: WindParams | None = None) -> jax.Array:
    """Gust velocities (n_steps, 3) in (x, y, z) [m/s], the same sequence the simulator uses.
    ``key``: a typed key or a raw ``jax.random.PRNGKey`` (:func:`quadjax._base.rng.as_key`)."""
    n_steps = check_count("n_steps", n_steps)
    check_positive("dt", dt)
    key = rng.as_key(key)
    params = WindParams() if params is None else params
    check_wind(params)
    return _dryden_gust(key, n_steps, float(dt), params)


@jit(static_argnums=(1, 2))
def _dryden_gust(key, n_steps, dt, params):
    model = discretise(params, dt)
    noise = block_noise(noise_keys(key), 0, n_steps, model.a_d.dtype)

    def body(x, n):
        return step(x, WindInputs(n), model, None)  # pyright: ignore[reportArgumentType] - the model holds dt

    _, out = jax.lax.scan(body, init(model, key), noise)
    return out


def wind_params_from_altitude(h_m: float, w20: float, **kw) -> WindParams:
    """MIL-F-8785C low-altitude lengths and intensities from altitude ``h_m`` [m] and the wind
    speed at 20 ft ``w20`` [m/s], with the feet formulas applied in feet (h < 1000 ft).

    Airspeed defaults to ``w20`` (docs/modelling.md §4); extra keywords override fields.
    """
    check_range("h_m", h_m, 0.0, 1000 * FEET, lo_open=True)
    h = h_m / FEET
    denom = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20
    sigma_uv = sigma_w / denom**0.4
    l_uv = h / denom**1.2 * FEET
    fields = dict(
        l_u=l_uv, l_v=l_uv, l_w=h * FEET, sigma_u=sigma_uv, sigma_v=sigma_uv,
        sigma_w=sigma_w, airspeed=w20,
    )  # fmt: skip
    fields.update(kw)
    return WindParams(**fields)


def one_sided_spectrum(omega, wp: WindParams):
    """Analytic one-sided Dryden spectra (3, n) of (u, v, w) at angular frequencies ``omega``."""
    v = wp.airspeed
    out = []
    for axis, (length, sigma) in enumerate(
        ((wp.l_u, wp.sigma_u), (wp.l_v, wp.sigma_v), (wp.l_w, wp.sigma_w))
    ):
        x = (length * omega / v) ** 2
        if axis == 0:
            out.append(2 * sigma**2 * length / (math.pi * v) / (1 + x))
        else:
            out.append(sigma**2 * length / (math.pi * v) * (1 + 3 * x) / (1 + x) ** 2)
    return jnp.stack(out) * wp.scale**2
