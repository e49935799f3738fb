import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.models import fuzzy


def naive_basis(v1, v2, c, s):
    mu1 = np.exp(-0.5 * ((v1 - c) / s) ** 2)
    mu2 = np.exp(-0.5 * ((v2 - c) / s) ** 2)
    rules = np.outer(mu1, mu2).reshape(-1)
    return rules / rules.sum()


@pytest.mark.parametrize("row", [0, 3])
def test_basis_equals_naive_ratio_where_that_is_defined(row):
    c, s = fuzzy.centres_and_widths()
    rng = np.random.default_rng(1)
    scale = 0.3 if row == 0 else 12.0
    for v1, v2 in rng.normal(scale=scale, size=(50, 2)):
        got = fuzzy.basis(jnp.asarray([v1]), jnp.asarray([v2]), c[row : row + 1], s[row : row + 1])
        assert got.shape == (1, 9)
        got = got[0]
        np.testing.assert_allclose(
            got, naive_basis(v1, v2, np.asarray(c[row]), float(s[row])), rtol=1e-4, atol=1e-7
        )


def test_basis_sums_to_one_and_is_finite_for_extreme_inputs():
    c, s = fuzzy.centres_and_widths()
    v = jnp.asarray([0.0, np.pi / 3, -np.pi, 1e3, -1e6, 1e30, 3e38])
    for row in (0, 5):
        # one subsystem, the inputs on the batch axis: (1, 9, batch)
        phi = fuzzy.basis(v[None], v[::-1][None], c[row : row + 1], s[row : row + 1])
        assert phi.shape == (1, 9, len(v))
        assert bool(jnp.all(jnp.isfinite(phi)))
        np.testing.assert_allclose(jnp.sum(phi, axis=1), 1.0, atol=1e-6)
    # far from the centres the naive ratio is 0/0; the softmax picks the nearest set
    phi = fuzzy.basis(jnp.asarray([np.pi / 3]), jnp.asarray([0.0]), c[2:3], s[2:3])[0]
    assert float(phi.reshape(3, 3)[2].sum()) > 0.999  # input 1 sits in the set "+0.26"
    with np.errstate(invalid="ignore"):
        assert np.isnan(naive_basis(1e3, 0.0, np.asarray(c[2]), float(s[2]))).any()


def test_batch_last_basis_matches_each_flight_alone():
    """The batch-last layout: (n, 9, B) columns equal the single-flight (n, 9) results."""
    c, s = fuzzy.centres_and_widths()
    rng = np.random.default_rng(2)
    v1, v2 = rng.normal(scale=0.3, size=(2, 6, 5))
    batched = fuzzy.basis(jnp.asarray(v1), jnp.asarray(v2), c, s)
    assert batched.shape == (6, 9, 5)
    for b in range(5):
        one = fuzzy.basis(jnp.asarray(v1[:, b]), jnp.asarray(v2[:, b]), c, s)
        np.testing.assert_allclose(batched[..., b], one, rtol=1e-5, atol=1e-9)


def test_one_exponential_form_equals_the_softmax_and_its_gradient_float64():
    import jax

    with jax.enable_x64(True):
        c, s = fuzzy.centres_and_widths(jnp.float64)

        def softmax_sets(v, row):
            logmu = -0.5 * ((v - c[row]) / s[row]) ** 2
            return jax.nn.softmax(logmu)

        for row in (0, 4):
            grid = jnp.concatenate([jnp.linspace(-3, 3, 61) * c[row, 2], jnp.asarray([0.0])])
            got = fuzzy.normalised_sets(grid[None], c[row : row + 1], s[row : row + 1])[0]
            want = jax.vmap(lambda v, r=row: softmax_sets(v, r))(grid).T
            np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
            for v in (0.0, 0.3 * float(c[row, 2]), -1.7 * float(c[row, 2])):  # 0: the branch point
                jac = jax.jacfwd(lambda x, r=row: fuzzy.normalised_sets(
                    x[None, None], c[r : r + 1], s[r : r + 1])[0, :, 0])(jnp.float64(v))  # fmt: skip
                ref = jax.jacfwd(lambda x, r=row: softmax_sets(x, r))(jnp.float64(v))
                np.testing.assert_allclose(jac, ref, rtol=1e-12, atol=1e-14)
