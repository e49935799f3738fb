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
system (u: 1 state, v: 2, w: 2). Exact discretisation (Van Loan):
:math:`A_d = e^{A\,dt}`, :math:`Q_d = \int_0^{dt} e^{At} B q B^\top e^{A^\top t} dt`, and
:math:`x_{k+1} = A_d x_k + \mathrm{chol}(Q_d)\,n_k`, :math:`n_k \sim N(0, I)`. The initial
state is drawn from the stationary covariance :math:`P = A_d P A_d^\top + Q_d`, so there is
no start-up transient. Axes: (u, v, w) map to (x, y, z).

Randomness: a trajectory's gust is a pure function of its key. The initial state uses
``jax.random.normal(fold_in(key, 0), (5,))``; the five normals of step k are
:func:`quadjax.rng.counter_normals` of the noise key ``fold_in(key, 1)`` at counter k (the
Threefry hash of the counter pairs (k, 0), (k, 1), (k, 2), all six output words used). So a
gust does not depend on how many steps are recorded or how runs are batched, and
:func:`dryden_gust` gives the same numbers as a sweep. Resolution (speed issue): this
stream replaced ``normal(fold_in(noise_key, k), (5,))``, which costs six hashes per step
(a fold-in, then one per 32-bit word) against three here, and made the gust draws cost
scenario 2 half a step of scenario 1; the statistics are the same (the variance, spectrum
and autocorrelation tests), the realisations are not. The rollout draws the noise of a
whole block of steps at once (:func:`block_noise`), outside the step's loop.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import expm

from quadjax import rng
from quadjax.compiling import jit
from quadjax.params import SimConfig, WindParams
from quadjax.validation import check_count, check_positive, check_range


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


def continuous_system(wp: WindParams, dtype=None):
    """Continuous (A (5,5), B (5,3), C (3,5)) of the three forming filters (unit gust scale)."""
    f = lambda x: jnp.asarray(x, dtype or jnp.result_type(float))  # noqa: E731
    v = f(wp.airspeed)
    a = jnp.zeros((N_STATES, N_STATES), v.dtype)
    b = jnp.zeros((N_STATES, 3), v.dtype)
    c = jnp.zeros((3, N_STATES), v.dtype)
    tu = f(wp.l_u) / v
    ku = f(wp.sigma_u) * jnp.sqrt(2 * f(wp.l_u) / (math.pi * v))
    a = a.at[0, 0].set(-1 / tu)
    b = b.at[0, 0].set(1.0)
    c = c.at[0, 0].set(ku / tu)
    for axis, (length, sigma) in enumerate(((wp.l_v, wp.sigma_v), (wp.l_w, wp.sigma_w)), 1):
        i = 2 * axis - 1  # states 1-2 (v) and 3-4 (w)
        t = f(length) / v
        k = f(sigma) * jnp.sqrt(f(length) / (math.pi * v))
        p = 1 / t
        a = a.at[i, i + 1].set(1.0).at[i + 1, i].set(-(p**2)).at[i + 1, i + 1].set(-2 * p)
        b = b.at[i + 1, axis].set(1.0)
        c = c.at[axis, i].set(k / t**2).at[axis, i + 1].set(k * math.sqrt(3) / t)
    return a, b, c


def van_loan(a, bqb, dt):
    """Exact discretisation: (A_d, Q_d) for dx = A x dt + noise of intensity ``bqb``."""
    n = a.shape[0]
    m = jnp.block([[-a, bqb], [jnp.zeros_like(a), a.T]]) * dt
    e = expm(m)
    a_d = e[n:, n:].T
    q_d = a_d @ e[:n, n:]
    return a_d, 0.5 * (q_d + q_d.T)


def continuous_lyapunov(a, bqb):
    """Solve A P + P A^T + BqB^T = 0 (the stationary covariance, exact for the discretised
    process too); better conditioned in float32 than the discrete form ``(I - A_d (x)
    A_d) vec P = vec Q_d``, nearly singular at small dt."""
    n = a.shape[0]
    eye = jnp.eye(n, dtype=a.dtype)
    lhs = jnp.kron(eye, a) + jnp.kron(a, eye)
    p = jnp.linalg.solve(lhs, -bqb.reshape(-1)).reshape(n, n)
    return 0.5 * (p + p.T)


def _chol(m):
    # Q_d is ill-conditioned at small dt (eigenvalues ~dt and ~dt^3, though the correlation
    # of a filter's two states is only sqrt(3)/2), and the stationary covariance's states
    # differ in scale by the cube of a time constant (1e8 for a 500 m length at 1 m/s). A
    # jitter of 10 float eps of each diagonal entry keeps the factor finite in float32
    # whatever the scales, and is invisible in float64. (One of 10 eps of the trace on
    # every diagonal entry made, in float32, the per-step noise of the v and w filters'
    # first states 11x too large at dt = 1 ms, and a w state's stationary variance 12x too
    # large at that length: tests/test_wind.py.)
    eps = jnp.finfo(m.dtype).eps
    return jnp.linalg.cholesky(m + 10 * eps * jnp.diag(jnp.diag(m)))


def discretise(wp: WindParams, dt, intensity=math.pi) -> WindModel:
    """The gust filter discretised exactly at step ``dt``; ``intensity`` is the noise's q."""
    a, b, c = continuous_system(wp)
    bqb = intensity * b @ b.T
    a_d, q_d = van_loan(a, bqb, dt)
    p = continuous_lyapunov(a, bqb)
    return WindModel(a_d, _chol(q_d), _chol(p), jnp.asarray(wp.scale, a.dtype) * c)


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
    ``counter_normals(noise_key, k, 5)`` (:func:`quadjax.rng.block_normals`)."""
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
    ``key``: a typed key or a raw ``jax.random.PRNGKey`` (:func:`quadjax.rng.as_key`)."""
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
        return step(x, WindInputs(n), model, None)  # no loop here: the model holds dt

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
