"""quadjax.estimate_probability on limit states whose p is known in closed form, in many
standard-normal dimensions: a linear one (a half-space at distance beta), an aggregate one
(||u||^2 above a chi-square quantile, where FORM and importance sampling around a design
point fail by design) and a series system of two design points. Checked: the point is
unbiased within its coefficient of variation, the 95 % interval covers p at about its
nominal rate over repeats, auto picks plain Monte Carlo where the budget sees the event,
the budget is never exceeded, and Au and Beck's gamma on chains of known correlation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import quadjax
from quadjax.analysis import estimators as E


def linear(dim, p):
    beta = -stats.norm.ppf(p)
    a = jnp.ones(dim) / math.sqrt(dim)
    return jax.jit(lambda u: a @ u - beta)


def aggregate(dim, p):
    q = stats.chi2.isf(p, dim)
    return jax.jit(lambda u: (jnp.sum(u * u, axis=0) - q) / math.sqrt(2 * dim))


def series(dim, p):
    """Failure where u_0 or u_1 passes beta: p = 1 - (1 - Phi(-beta))^2."""
    beta = -stats.norm.ppf(1 - math.sqrt(1 - p))
    return jax.jit(lambda u: jnp.maximum(u[0], u[1]) - beta)


TOYS = {"linear": linear, "aggregate": aggregate, "series": series}


def _repeats(toy, dim, p, runs, flights, **kw):
    g = TOYS[toy](dim, p)
    return [quadjax.estimate_probability(g, dim, flights=flights, seed=s, **kw)
            for s in range(runs)]  # fmt: skip


def _check_coverage(results, p, low):
    done = [r for r in results if r.p is not None]
    assert len(done) >= 0.9 * len(results)
    ratios = np.array([r.p / p for r in done])
    covered = np.mean([r.ci_low <= p <= r.ci_high for r in done])
    cov = np.median([r.cov for r in done])
    # the bias: the mean of the repeats within their own spread's standard error, and
    # within the estimate's coefficient of variation
    sem = ratios.std(ddof=1) / math.sqrt(len(ratios))
    assert abs(ratios.mean() - 1) < 3 * sem + 0.5 * cov, (ratios.mean(), sem, cov)
    # the reported coefficient of variation describes the repeats' spread
    assert 0.6 < ratios.std(ddof=1) / cov < 1.6, (ratios.std(ddof=1), cov)
    assert low <= covered <= 0.995, covered


@pytest.mark.optimized  # 30 estimates a toy: their time is in running, not compiling
@pytest.mark.parametrize("toy", list(TOYS))
def test_subset_simulation_covers_p_in_a_thousand_dimensions(toy):
    """30 repeats at p = 3e-4 in 1,000 dimensions with 4,000 evaluations each: the
    interval covers p in at least 80 % of them (a 95 % interval seen 30 times falls below
    that with probability under 1 %)."""
    results = _repeats(toy, 1000, 3e-4, 30, 4000, method="subset", levels=4)
    assert all(r.method == "subset" and r.flights <= 4000 for r in results)
    _check_coverage(results, 3e-4, low=0.80)


@pytest.mark.slow
@pytest.mark.parametrize("p", [1e-3, 1e-5, 1e-7])
@pytest.mark.parametrize("toy", list(TOYS))
def test_subset_simulation_covers_p_in_ten_thousand_dimensions(toy, p):
    """100 repeats in 10,000 dimensions: the interval covers p in 88-99 % of them and the
    bias is within the coefficient of variation (the issue's validation)."""
    levels = round(-math.log10(p)) + 2
    results = _repeats(toy, 10_000, p, 100, 3000 * levels, method="subset", levels=levels)
    _check_coverage(results, p, low=0.88)


def test_auto_takes_monte_carlo_where_the_budget_sees_the_event():
    g = linear(50, 0.02)
    r = quadjax.estimate_probability(g, 50, flights=4000, seed=1)
    assert r.method == "mc" and "pilot" in r.reason and r.flights == 4000
    assert r.ci_low <= 0.02 <= r.ci_high and r.trace.shape == (4000,)
    rare = quadjax.estimate_probability(linear(50, 1e-5), 50, flights=4000, seed=1)
    assert rare.method == "subset" and rare.flights <= 4000


def test_a_budget_too_small_for_the_event_gives_no_estimate():
    """p = 1e-9 needs 9 levels; 2,000 evaluations planned for 3 cannot reach it: no
    point, no interval, and the reason names the level reached."""
    r = quadjax.estimate_probability(linear(20, 1e-9), 20, method="subset", flights=2000,
                                     levels=3, seed=0)  # fmt: skip
    assert r.p is None and r.ci_low is None and r.ci_high is None
    assert "budget" in r.reason and r.flights <= 2000
    assert r.worst_g is not None and r.worst_u.shape == (20,)


def test_the_worst_point_is_the_largest_margin_seen():
    g = linear(10, 1e-4)
    r = quadjax.estimate_probability(g, 10, method="subset", flights=1000, levels=4, seed=2)
    assert float(g(jnp.asarray(r.worst_u)[:, None])[0]) == pytest.approx(r.worst_g, abs=1e-5)
    assert r.worst_g >= 0  # the last level holds failing points


def test_gamma_of_chains_of_known_correlation():
    """Chains of an indicator that never changes along a chain: gamma = ns - 1 (every
    state repeats the seed: Au and Beck's factor (1 + gamma) = ns, the chain counts once);
    independent states: gamma near 0."""
    rng = np.random.default_rng(0)
    seeds = rng.random(2000) < 0.3
    frozen = np.tile(seeds, (10, 1))
    assert E.chain_gamma(frozen) == pytest.approx(9.0, rel=0.02)
    iid = rng.random((10, 2000)) < 0.3
    assert abs(E.chain_gamma(iid)) < 0.3


def test_lognormal_interval_and_bad_input():
    lo, hi = E.lognormal_interval(1e-4, 0.2)
    s = math.sqrt(math.log(1.04))
    assert lo == pytest.approx(1e-4 * math.exp(-1.96 * s), rel=1e-3)
    assert math.sqrt(lo * hi) == pytest.approx(1e-4)
    g = linear(5, 0.1)
    with pytest.raises(quadjax.ValidationError, match="method"):
        quadjax.estimate_probability(g, 5, method="is")
    with pytest.raises(quadjax.ValidationError, match="p0"):
        quadjax.estimate_probability(g, 5, p0=0.3)
    with pytest.raises(quadjax.ValidationError, match="g"):
        quadjax.estimate_probability(lambda u: jnp.zeros(3), 5, flights=100)


@pytest.mark.parametrize("method, p", [("subset", 1e-5), ("mc", 0.05)])
def test_an_interrupted_run_resumes_to_the_uninterrupted_result(tmp_path, method, p):
    """A limit state that fails after a few batches interrupts the run; resumed from its
    checkpoint, the run ends with exactly the uninterrupted estimate and budget."""
    g = linear(30, p)
    kw = {"method": method, "flights": 3000, "seed": 4, "levels": 6}
    whole = quadjax.estimate_probability(g, 30, **kw)
    calls = {"n": 0}

    def flaky(u):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return g(u)

    path = tmp_path / "run.npz"
    with pytest.raises(KeyboardInterrupt):
        quadjax.estimate_probability(flaky, 30, checkpoint=path, **kw)
    again = quadjax.estimate_probability(g, 30, checkpoint=path, resume=True, **kw)
    assert (again.p, again.ci_low, again.ci_high, again.flights) == (
        whole.p,
        whole.ci_low,
        whole.ci_high,
        whole.flights,
    )
    other = {**kw, "seed": 5}
    with pytest.raises(quadjax.ValidationError, match="resume"):
        quadjax.estimate_probability(g, 30, checkpoint=path, resume=True, **other)
