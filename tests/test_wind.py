"""Dryden gust: exact stationary variance, sample statistics, spectrum, autocorrelation,
determinism, and the same sequence inside the simulator."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import quadjax
from quadjax._base.compiling import jit
from quadjax.models import wind
from quadjax.params import WindParams, as_arrays

SIGMA = np.array([0.68, 0.68, 0.34])


def van_loan(a, bqb, dt):
    """The reference discretisation (SciPy, float64): (A_d, Q_d) of dx = A x dt + noise of
    intensity ``bqb``, from the matrix exponential of Van Loan's block matrix."""
    a, bqb = np.asarray(a, np.float64), np.asarray(bqb, np.float64)
    n = a.shape[0]
    e = scipy.linalg.expm(np.block([[-a, bqb], [np.zeros_like(a), a.T]]) * dt)
    a_d = e[n:, n:].T
    return a_d, a_d @ e[:n, n:]


def test_discrete_stationary_variance_is_sigma_squared_float64():
    with jax.enable_x64(True):
        wp = WindParams()
        a, b, c = (np.asarray(x) for x in wind.continuous_system(wp))
        for dt in (1e-3, 0.05):
            a_d, q_d = van_loan(a, math.pi * b @ b.T, dt)
            p = scipy.linalg.solve_discrete_lyapunov(a_d, q_d)
            np.testing.assert_allclose(np.diag(c @ p @ c.T), SIGMA**2, rtol=1e-9)
            # the variance trap: unit intensity gives sigma^2 / pi
            a_d1, q_d1 = van_loan(a, b @ b.T, dt)
            p1 = scipy.linalg.solve_discrete_lyapunov(a_d1, q_d1)
            np.testing.assert_allclose(np.diag(c @ p1 @ c.T), SIGMA**2 / math.pi, rtol=1e-9)
        # the model's stationary factor is the same covariance
        m = wind.discretise(wp, 1e-3)
        p_model = m.stationary_chol @ m.stationary_chol.T
        np.testing.assert_allclose(np.diag(m.c @ p_model @ m.c.T), SIGMA**2, rtol=1e-8)


WINDS = {
    "paper": WindParams(),
    "long": WindParams(l_u=500.0, l_v=300.0, airspeed=1.0),
    "short": WindParams(l_u=1.0, l_v=0.5, l_w=0.2, airspeed=30.0),
}


@pytest.mark.parametrize("name", WINDS)
def test_closed_form_discretisation_is_van_loans(name):
    """The closed form against SciPy in float64, at steps whose s = 2 p dt spans both of the
    moments' branches (2e-4 to 900): A_d against the matrix exponential, the stationary
    covariance P against the Lyapunov equation, and Q_d, filter by filter, against Van
    Loan's exponential where s <= 2 (it grows as exp(s) inside) and against the identity
    Q_d = P - A_d P A_d^T above (which cancels as s -> 0). Each entry to 1e-12 of its
    row's or its diagonal's scale."""
    with jax.enable_x64(True):
        wp = WINDS[name]
        a, b, _ = (np.asarray(x) for x in wind.continuous_system(wp))
        bqb = math.pi * b @ b.T
        p_ref = scipy.linalg.solve_continuous_lyapunov(a, -bqb)
        poles = [-a[0, 0], -a[2, 2] / 2, -a[4, 4] / 2]
        for dt in (1e-4, 1e-3, 0.01, 0.05, 0.3, 1.0, 3.0):
            m = wind.discretise(wp, dt)
            a_ref = scipy.linalg.expm(a * dt)
            q_ref = van_loan(a, bqb, dt)[1]
            q_far = p_ref - a_ref @ p_ref @ a_ref.T
            for i, block in enumerate(wind._BLOCKS):
                if 2 * poles[i] * dt > 2:
                    q_ref[np.ix_(block, block)] = q_far[np.ix_(block, block)]
            scale = np.max(np.abs(a_ref), axis=1, keepdims=True)
            np.testing.assert_allclose(np.asarray(m.a_d) / scale, a_ref / scale, atol=1e-12)
            for f, ref in ((m.noise_chol, q_ref), (m.stationary_chol, p_ref)):
                cov = np.asarray(f) @ np.asarray(f).T
                d = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
                np.testing.assert_allclose(cov / d, ref / d, atol=1e-12, err_msg=f"dt={dt}")


def test_moments_are_the_integrals_and_smooth_across_their_branches():
    """g_n(s) = int_0^1 u^n exp(-su) du against quadrature, and the derivative of the
    discretisation in the airspeed against central differences (float64) on both sides
    of the branch at s = 1 and far from it."""
    with jax.enable_x64(True):
        u, w = np.polynomial.legendre.leggauss(40)
        u, w = (u + 1) / 2, w / 2
        for s in (0.0, 1e-6, 0.3, 1 - 1e-9, 1.0, 1 + 1e-9, 2.5, 40.0):
            g = np.asarray(wind._moments(jnp.asarray(s)))
            ref = [np.sum(w * u**n * np.exp(-s * u)) for n in range(3)]
            np.testing.assert_allclose(g, ref, rtol=1e-13)
        wp = WINDS["paper"]
        p_v = wp.airspeed / wp.l_v

        def entries(v, dt):
            m = wind.discretise(wp._replace(airspeed=v), dt)
            return jnp.concatenate([m.a_d.ravel(), m.noise_chol.ravel()])

        for s in (0.01, 1 - 1e-3, 1 + 1e-3, 5.0):
            dt = s / (2 * p_v)
            jac = np.asarray(jax.jacfwd(entries)(wp.airspeed, dt))
            h = 1e-5 * wp.airspeed
            fd = (
                np.asarray(entries(wp.airspeed + h, dt)) - np.asarray(entries(wp.airspeed - h, dt))
            ) / (2 * h)
            np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-8 * np.max(np.abs(fd)))


def test_u_axis_closed_form():
    with jax.enable_x64(True):
        wp = WindParams()
        m = wind.discretise(wp, 0.01)
        a = math.exp(-wp.airspeed * 0.01 / wp.l_u)
        assert float(m.a_d[0, 0]) == pytest.approx(a, rel=1e-12)
        q = float((m.noise_chol @ m.noise_chol.T)[0, 0] * m.c[0, 0] ** 2)
        assert q == pytest.approx(wp.sigma_u**2 * (1 - a**2), rel=1e-9)


@pytest.fixture(scope="module")
def many_gusts():
    dt, n, seeds = 0.05, 4000, 400
    keys = jax.random.split(jax.random.key(123), seeds)
    g = np.asarray(jax.vmap(lambda k: wind._dryden_gust(k, n, dt, WindParams()))(keys))
    return dt, g


def test_sample_std_within_5_percent(many_gusts):
    _, g = many_gusts
    std = g.reshape(-1, 3).std(axis=0)
    np.testing.assert_allclose(std, SIGMA, rtol=0.05)
    assert np.all(np.abs(g.reshape(-1, 3).mean(axis=0)) < 0.05 * SIGMA)


def test_spectrum_matches_dryden(many_gusts):
    dt, g = many_gusts
    nper = 1024
    f, s = scipy.signal.welch(g, fs=1 / dt, nperseg=nper, axis=1)  # one-sided, per Hz
    s = s.mean(axis=0)  # (freqs, 3)
    band = (f >= 4 / (nper * dt)) & (f <= 0.25 / dt)
    omega = 2 * np.pi * f[band]
    analytic = 2 * np.pi * np.asarray(wind.one_sided_spectrum(jnp.asarray(omega), WindParams())).T
    ratio = s[band] / analytic
    np.testing.assert_allclose(np.median(ratio, axis=0), 1.0, atol=0.10)


def test_u_autocorrelation_is_exponential(many_gusts):
    dt, g = many_gusts
    wp = WindParams()
    u = g[:, :, 0]
    for lag_s in (1.0, 3.0, 7.0):
        lag = int(lag_s / dt)
        rho = np.mean(u[:, lag:] * u[:, :-lag]) / np.mean(u * u)
        assert rho == pytest.approx(math.exp(-wp.airspeed * lag_s / wp.l_u), abs=0.04)


def test_same_seed_same_bits_different_seeds_independent():
    a = np.asarray(quadjax.dryden_gust(jax.random.key(5), 3000, 1e-3))
    b = np.asarray(quadjax.dryden_gust(jax.random.key(5), 3000, 1e-3))
    c = np.asarray(quadjax.dryden_gust(jax.random.key(6), 3000, 1e-3))
    assert a.shape == (3000, 3) and np.array_equal(a, b) and not np.allclose(a, c)
    # a shorter request is a prefix of a longer one
    d = np.asarray(quadjax.dryden_gust(jax.random.key(5), 1000, 1e-3))
    np.testing.assert_array_equal(d, a[:1000])


def test_simulator_uses_the_same_gust_whatever_is_recorded():
    g = np.asarray(quadjax.dryden_gust(jax.random.key(7), 500, 1e-3))
    every = quadjax.simulate(2, seed=7, duration=0.5, record_every=1).arrays()["gust"]
    sparse = quadjax.simulate(2, seed=7, duration=0.5, record_every=50).arrays()["gust"]
    np.testing.assert_allclose(every[:500], g, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sparse[:10], g[::50], rtol=1e-5, atol=1e-6)


def test_altitude_formulas_reproduce_the_papers_numbers_in_feet():
    # the paper put h = 3 straight into the feet formulas
    wp = wind.wind_params_from_altitude(3 * wind.FEET, 3.4)
    assert wp.l_u / wind.FEET == pytest.approx(23.568, rel=2e-3)
    assert wp.sigma_u == pytest.approx(0.68, rel=1e-2) and wp.sigma_w == pytest.approx(0.34)
    # 3 m is 9.84 ft: longer scales, same W20
    wp3 = wind.wind_params_from_altitude(3.0, 3.4)
    assert wp3.l_w == pytest.approx(3.0) and wp3.l_u > 20


@pytest.mark.parametrize("x64", [False, True])
@pytest.mark.parametrize("written_out", [True, False])
def test_batch_last_draws_are_jax_randoms_bit_for_bit(x64, written_out):
    """quadjax._base.rng hashes batch-last; its numbers are jax.random's, exactly (in the other
    counter layout, by calling jax.random)."""
    from quadjax._base import rng

    with jax.enable_x64(x64), jax.threefry_partitionable(written_out):
        assert rng.written_out() is written_out
        dtype = jnp.float64 if x64 else jnp.float32
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(11), i))(jnp.arange(9))
        steps = jnp.arange(4).reshape(4, 1)
        got = rng.fold_in(keys, steps)  # (4, 9)
        want = jax.vmap(lambda k: jax.vmap(lambda s: jax.random.fold_in(k, s))(steps[:, 0]))(keys)
        assert np.array_equal(
            jax.random.key_data(got), np.swapaxes(jax.random.key_data(want), 0, 1)
        )
        normals = jit(lambda k: rng.normal(k, 5, dtype))(got)  # (5, 4, 9)
        ref = jax.vmap(jax.vmap(lambda k: jax.random.normal(k, (5,), dtype)))(got)  # (4, 9, 5)
        assert normals.dtype == dtype
        np.testing.assert_array_equal(np.asarray(normals), np.moveaxis(np.asarray(ref), -1, 0))


def test_written_out_threefry_is_the_published_hash_and_jaxs_primitive():
    """rng.threefry2x32 gives Random123's known answers for Threefry-2x32-20 and equals
    JAX's primitive bit for bit on random words."""
    from jax.extend.random import threefry2x32_p

    from quadjax._base import rng

    u32 = lambda v: jnp.asarray(v, jnp.uint32)  # noqa: E731
    known = [  # (key, counter) -> output, Random123's kat_vectors for threefry2x32_20
        ((0, 0), (0, 0), (0x6B200159, 0x99BA4EFE)),
        ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
        ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0)),
    ]
    for key, ctr, out in known:
        got = rng.threefry2x32(u32(key[0]), u32(key[1]), u32(ctr[0]), u32(ctr[1]))
        assert [int(w) for w in got] == list(out)
    words = jax.random.bits(jax.random.key(3), (4, 257), jnp.uint32)
    got = jit(rng.threefry2x32)(*words)
    want = threefry2x32_p.bind(*words)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_a_batch_flies_the_gusts_of_dryden_gust():
    """In a batch-last rollout every trajectory's gust is dryden_gust of its own key."""
    from quadjax.analysis.sampling import trajectory_keys
    from quadjax.loop.closed_loop import rollout

    sc = quadjax.build(2, duration=0.2, record_every=1)
    gk, _ = trajectory_keys(4, np.arange(3))
    _, s, _ = jit(lambda k: rollout(as_arrays(sc.params), k, sc.ref_fn, sc.config))(gk)
    assert s.gust.shape == (201, 3, 3)  # (time, xyz, batch)
    for i in range(3):
        g = np.asarray(quadjax.dryden_gust(gk[i], 200, 1e-3))
        np.testing.assert_allclose(np.asarray(s.gust)[:200, :, i], g, rtol=1e-5, atol=1e-6)


def test_the_filter_matrices_have_no_entries_across_filters():
    """wind._matvec skips the zeros of the block structure: they must be exact zeros."""
    with jax.enable_x64(True):
        m = wind.discretise(WindParams(), 1e-3)
        block = np.array(wind._BLOCK_OF)
        across = block[:, None] != block[None, :]
        for a in (m.a_d, m.noise_chol, m.stationary_chol):
            assert np.all(np.asarray(a)[across] == 0.0)
        for a in (m.noise_chol, m.stationary_chol):
            assert np.all(np.triu(np.asarray(a), 1) == 0.0)
        assert np.all(np.asarray(m.c)[np.arange(3)[:, None] != block[None, :]] == 0.0)
        x = jnp.asarray(np.random.default_rng(0).normal(size=(5, 7)))
        for a, lower in ((m.a_d, False), (m.noise_chol, True)):
            np.testing.assert_allclose(wind._matvec(a, x, lower), a @ x, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(wind.gust(x, m), m.c @ x, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize(
    "wp", [WindParams(), WindParams(l_u=500.0, l_v=300.0, airspeed=1.0)], ids=["paper", "long"]
)
def test_float32_factors_carry_every_states_own_variance(wp):
    """The Cholesky factors in float32 (the default) reproduce each state's variance, the
    per-step noise's and the stationary one's, as float64 does. The states differ in
    scale by the cube of a time constant, so a jitter scaled by the trace, not by each
    diagonal entry, swamps the small ones: it made the per-step noise of the v and w
    filters' first states 11x too large at dt = 1 ms (the paper's wind too), and at a
    500 m length and 1 m/s a w state's stationary variance 12x too large."""
    with jax.enable_x64(False):  # also under JAX_ENABLE_X64=1 (.ci/run)
        m32 = jit(lambda p: wind.discretise(p, 1e-3))(as_arrays(wp))
    assert m32.noise_chol.dtype == jnp.float32
    with jax.enable_x64(True):
        m64 = wind.discretise(wp, 1e-3)

    def diag_cov(f):
        f = np.asarray(f, np.float64)
        return np.diag(f @ f.T)

    for name in ("noise_chol", "stationary_chol"):
        np.testing.assert_allclose(
            diag_cov(getattr(m32, name)), diag_cov(getattr(m64, name)), rtol=2e-5, err_msg=name
        )
