"""quadjax._base.vecmath against NumPy's correctly rounded functions, in float64 and float32, and
its derivatives against the analytic ones and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax._base import vecmath
from quadjax._base.compiling import jit

FUNCS = [("sin", vecmath.sin, np.sin), ("cos", vecmath.cos, np.cos),
         ("arctan", vecmath.arctan, np.arctan)]  # fmt: skip


def _ulps(got, ref, dtype):
    """|got - ref| in units of the last place of ``ref`` rounded to ``dtype`` (a floor at
    the smallest normal, so results near zero count their absolute error)."""
    scale = np.spacing(np.maximum(np.abs(ref), np.finfo(dtype).tiny).astype(dtype))
    return np.abs(got - ref) / scale.astype(np.float64)


@pytest.mark.parametrize("name,f,ref", FUNCS)
def test_float64_within_two_ulps_over_wide_ranges(name, f, ref):
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-10, 10, 20000), rng.uniform(-1e6, 1e6, 20000),
                        rng.standard_normal(2000) * 1e-8, np.arange(-50, 51) * np.pi / 4])  # fmt: skip
    with jax.enable_x64(True):
        got = np.asarray(jit(f)(jnp.asarray(x, jnp.float64)))
    assert got.dtype == np.float64
    assert _ulps(got, ref(x), np.float64).max() <= 2.0


@pytest.mark.parametrize("name,f,ref", FUNCS)
def test_float32_within_three_ulps_near_the_flight_range(name, f, ref):
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.uniform(-10, 10, 20000), rng.standard_normal(2000) * 1e-5,
                        rng.uniform(-1e4, 1e4, 20000)]).astype(np.float32)  # fmt: skip
    got = np.asarray(jit(f)(x)).astype(np.float64)
    r = ref(x.astype(np.float64))
    near = np.abs(x) <= 10
    assert _ulps(got[near], r[near], np.float32).max() <= 3.0
    # far out the reduction is exact, the absolute error stays a rounding of the result
    assert np.abs(got - r).max() <= 2e-7


def test_special_values():
    x = np.array([0.0, np.inf, -np.inf, np.nan], np.float32)
    s, c = (np.asarray(v) for v in vecmath.sincos(x))
    np.testing.assert_array_equal(s[:1], [0.0])
    np.testing.assert_array_equal(c[:1], [1.0])
    assert np.isnan(s[1:]).all() and np.isnan(c[1:]).all()
    a = np.asarray(vecmath.arctan(np.array([0.0, -0.0, np.inf, -np.inf, np.nan], np.float32)))
    np.testing.assert_array_equal(a[:4], np.float32([0.0, -0.0, np.pi / 2, -np.pi / 2]))
    assert np.signbit(a[1]) and np.isnan(a[4])
    # beyond the range of an exact reduction: NaN, never a wrong number
    assert np.isnan(np.asarray(vecmath.sin(np.float32(1e9))))


def test_integer_input_is_promoted():
    np.testing.assert_allclose(np.asarray(vecmath.cos(jnp.arange(3))), np.cos(np.arange(3)),
                               rtol=1e-6)  # fmt: skip


@pytest.mark.parametrize("name,f,ref", FUNCS)
def test_derivatives_are_the_analytic_ones_and_match_finite_differences(name, f, ref):
    d_ref = {"sin": np.cos, "cos": lambda x: -np.sin(x), "arctan": lambda x: 1 / (1 + x * x)}
    x = np.array([-7.0, -2.5, -0.7, -0.3, 0.0, 0.2, 0.5, 1.0, 2.414, 3.0, 40.0])
    with jax.enable_x64(True):
        g = np.asarray(jax.vmap(jax.grad(f))(jnp.asarray(x)))
        h = 1e-6
        fd = (np.asarray(f(jnp.asarray(x + h))) - np.asarray(f(jnp.asarray(x - h)))) / (2 * h)
        second = np.asarray(jax.vmap(jax.grad(jax.grad(f)))(jnp.asarray(x)))
    np.testing.assert_allclose(g, d_ref[name](x), rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(g, fd, rtol=1e-8, atol=1e-9)
    fd2 = (d_ref[name](x + h) - d_ref[name](x - h)) / (2 * h)
    np.testing.assert_allclose(second, fd2, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("x64", [False, True])
def test_layout_select_is_jnp_where_in_values_dtypes_and_derivatives(x64):
    """layout.select (the step's jnp.where without its jit wrapper) broadcasts, promotes
    and differentiates as jnp.where does, and nests no jaxpr of its own."""
    from quadjax._base.layout import select

    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        rng = np.random.default_rng(0)
        a = jnp.asarray(rng.normal(size=(3, 5)), dtype)
        b = jnp.asarray(rng.normal(size=(5,)), dtype)
        cond = jnp.asarray(rng.normal(size=(5,)) > 0)
        for args in (
            (cond, a, b),
            (cond, a, 0.0),
            (cond, 2, b),
            (a > 0, a, jnp.nan),
            (cond, 1.0, 0.0),
        ):
            got, want = select(*args), jnp.where(*args)
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        f = lambda s: jnp.sum(s * select(cond, a * s, jnp.sin(b) / s))  # noqa: E731
        g = lambda s: jnp.sum(s * jnp.where(cond, a * s, jnp.sin(b) / s))  # noqa: E731
        assert float(jax.grad(f)(dtype(1.3))) == float(jax.grad(g)(dtype(1.3)))
        eqns = jax.make_jaxpr(lambda x: select(cond, x, b))(a).jaxpr.eqns
        assert not any(e.primitive.name in ("pjit", "jit") for e in eqns)
