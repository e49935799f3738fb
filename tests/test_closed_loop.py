"""Closed-loop accuracy against the paper's scenarios, convergence in dt, integrators,
recompilation and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax._base.compiling import jit
from quadjax.loop.closed_loop import rollout, rollout_jit
from quadjax.models import reference
from quadjax.params import Integrator, RefDerivative, Saturation, as_arrays

from .conftest import jit_cache_size


def test_scenario1_accuracy(scenario1_flight):
    m = scenario1_flight.metrics
    assert not m.diverged
    assert np.all(m.max_abs_err[:3] < 0.05), m.max_abs_err  # 5 cm on each axis, t >= 10 s
    assert m.max_abs_err[3] < 0.02  # yaw [rad]
    assert max(m.max_roll_deg, m.max_pitch_deg) < 20
    assert 0.0 <= m.force_min_n and m.force_max_n <= 8.0
    assert abs(float(m.energy_j) - 621.0) < 0.05 * 621.0


def test_scenario1_records_the_whole_run(scenario1_flight):
    s = scenario1_flight.arrays()
    assert s["t"][0] == 0.0 and abs(s["t"][-1] - 60.0) < 1e-3
    n = len(s["t"])
    for key, shape in [("pos", (n, 3)), ("att", (n, 3)), ("forces", (n, 4)), ("power", (n,))]:
        assert s[key].shape == shape
    # the recorded reference is the circle itself
    t = s["t"]
    np.testing.assert_allclose(
        s["pos_ref"][:, 0], 1 - np.sin(np.pi * t / 30 + np.pi / 2), atol=1e-5
    )
    np.testing.assert_allclose(
        s["pos_ref"][:, 2], 5 - 3 * np.sin(np.pi * t / 30 + np.pi / 2), atol=1e-4
    )


def test_scenario3_attitude_and_accuracy_over_the_whole_flight():
    """The paper's Fig. 16 keeps pitch within about +-10 deg and roll within -20..+10 deg
    over the spiral; with the paper's observer form (docs/modelling.md §3) the transient stays there, and
    after 10 s each axis tracks within 5 cm despite the +40 % inertia."""
    f = quadjax.simulate(3)
    s = f.arrays()
    assert not f.metrics.diverged
    assert abs(s["t"][-1] - 40.0) < 1e-3
    att = np.degrees(s["att"])
    assert np.abs(att[:, 1]).max() <= 15.0, np.abs(att[:, 1]).max()
    assert np.abs(att[:, 0]).max() <= 22.0, np.abs(att[:, 0]).max()
    late = s["t"] >= 10.0
    err = np.abs(s["pos"][late] - s["pos_ref"][late]).max(axis=0)
    assert np.all(err <= 0.05), err
    assert np.all(f.metrics.max_abs_err[:3] <= 0.05)
    assert f.scenario.params.plant.ix == pytest.approx(1.4 * f.scenario.params.nominal.ix)


def test_scenario3_thrust_reading_of_the_observer_pitches_far_more():
    """The alternative reading (thrust expression at the estimated attitude) is still there as an
    option and shows the large transient the paper's figure does not have."""
    paper = quadjax.simulate(3, duration=4.0)
    thrust = quadjax.simulate(3, duration=4.0, observer_xy="thrust")
    assert thrust.scenario.config.observer_xy is quadjax.params.ObserverXY.THRUST
    assert float(thrust.metrics.max_pitch_deg) > 2.0 * float(paper.metrics.max_pitch_deg)


def test_halving_dt_changes_errors_little(scenario1_flight):
    half = quadjax.simulate(1, dt=5e-4)
    a, b = scenario1_flight.metrics, half.metrics
    np.testing.assert_allclose(b.rms, a.rms, rtol=0.05, atol=2e-4)
    np.testing.assert_allclose(b.max_abs_err, a.max_abs_err, rtol=0.1, atol=5e-4)
    assert abs(float(b.energy_j - a.energy_j)) < 0.005 * float(a.energy_j)


@pytest.mark.parametrize(
    "changes",
    [{"integrator": Integrator.RK4}, {"ref_derivative": RefDerivative.BACKWARD}],
    ids=["rk4", "backward-difference"],
)
def test_variants_agree_with_default(scenario1_flight, changes):
    other = quadjax.simulate(1, **changes)
    after = scenario1_flight.samples.t >= 10.0  # they differ in the start-up transient
    diff = float(np.abs(other.samples.pos - scenario1_flight.samples.pos)[after].max())
    assert diff < 0.01, diff
    assert np.all(other.metrics.max_abs_err[:3] < 0.05)


def test_closed_loop_settles_on_a_hover_reference():
    sc = quadjax.get_scenario(1)
    sc = sc.replace(
        ref_fn=reference.hover,
        params=sc.params._replace(reference=reference.HoverParams(z=2.0, psi=0.2)),
    )
    f = quadjax.simulate(sc, duration=30.0)
    last = f.arrays()
    tail = last["t"] > 25
    # z keeps a ~1 cm offset: the sigma-modification leaks the adaptive weights (1/sigma1 = 100 s)
    assert np.abs(last["pos"][tail] - [0.0, 0.0, 2.0]).max() < 0.02
    assert np.abs(last["att"][tail] - [0.0, 0.0, 0.2]).max() < 0.005
    assert np.abs(last["vel"][tail]).max() < 5e-3
    assert np.abs(last["forces"][tail] / (0.486 * 9.81 / 4) - 1).max() < 0.01


def test_changing_gains_seed_ic_or_reference_never_recompiles():
    quadjax.simulate(1, duration=0.5)
    n = jit_cache_size(rollout_jit)
    sc = quadjax.get_scenario(1)
    g = sc.params.gains._replace(c1=sc.params.gains.c1 * 1.1, gamma=sc.params.gains.gamma * 0.5)
    quadjax.simulate(1, duration=0.5, gains=g, seed=3)
    p = sc.params._replace(
        init=sc.params.init._replace(x1=np.asarray([0, 0, 0, 1.5, 0.1, 0])),
        reference=reference.CircleParams(az=2.0, omega=0.2),
    )
    quadjax.simulate(1, duration=0.5, params=p)
    assert jit_cache_size(rollout_jit) == n


def _short_cost(saturation):
    sc = quadjax.build(1, duration=0.25, record_every=0, saturation=saturation)

    def cost(log_gains):
        gains = sc.params.gains._replace(
            c1=jnp.exp(log_gains[0]), c2=jnp.exp(log_gains[1]), gamma=jnp.exp(log_gains[2])
        )
        p = as_arrays(sc.params._replace(gains=gains))
        _, _, m = rollout(p, jax.random.key(0), sc.ref_fn, sc.config)
        return m.tracking_cost + 1e-4 * m.effort + 1e-4 * m.energy_j

    g = sc.params.gains
    x0 = jnp.log(jnp.stack([jnp.asarray(g.c1), jnp.asarray(g.c2), jnp.asarray(g.gamma)]))
    return cost, x0


@pytest.mark.parametrize(
    "saturation",
    # the smooth one is also covered by tests/test_controllers.py (AFBC, smooth saturation)
    [Saturation.HARD, pytest.param(Saturation.SMOOTH, marks=pytest.mark.slow)],
)
def test_gradient_matches_central_differences_float64(saturation):
    with jax.enable_x64(True):
        cost, x0 = _short_cost(saturation)
        x0 = x0.astype(jnp.float64)
        grad, cost = jit(jax.grad(cost))(x0), jit(cost)
        assert bool(jnp.all(jnp.isfinite(grad)))  # the start saturates rotors at 0 N
        rng = np.random.default_rng(0)
        for _ in range(3):
            v = jnp.asarray(rng.normal(size=x0.shape))
            h = 1e-5
            fd = (cost(x0 + h * v) - cost(x0 - h * v)) / (2 * h)
            ad = jnp.vdot(grad, v)
            assert abs(float(ad - fd)) <= 1e-5 * abs(float(fd)) + 1e-10, (float(ad), float(fd))


def test_the_seeded_tangents_are_exact_zeros_and_stay_in_their_flight():
    """``simulate._with_tangents`` (the initial state's tangents, seeded so that the block
    scan is linearised once): the primal is the state itself, the added tangents are zeros,
    and a non-finite cotangent of one flight's state reaches no other flight's per-flight
    source; shared leaves (the step counter) are left alone."""
    from quadjax.loop.closed_loop import _with_tangents

    batch = (3,)
    state = {"x": jnp.arange(6.0).reshape(2, 3), "k": jnp.asarray(4, jnp.int32)}
    source = {"g": jnp.ones((2, 3)), "shared": jnp.ones(5)}

    def f(state, source):
        return _with_tangents(state, source, batch)

    out, out_dot = jax.jvp(lambda g: f(state, {**source, "g": g}), (source["g"],),
                           (jnp.ones((2, 3)),))  # fmt: skip
    assert np.array_equal(out["x"], state["x"]) and out["k"] == 4
    np.testing.assert_array_equal(out_dot["x"], np.zeros((2, 3)))  # the tangents are zeros
    _, vjp = jax.vjp(lambda x, g: f({"x": x, "k": state["k"]}, {**source, "g": g})["x"],
                     state["x"], source["g"])  # fmt: skip
    ct = jnp.ones((2, 3)).at[:, 0].set(jnp.nan)  # flight 0's cotangent is not finite
    ct_x, ct_g = vjp(ct)
    assert np.all(np.isnan(ct_x[:, 0])) and np.all(ct_x[:, 1:] == 1)  # the identity
    # seeded (unseeded, g would get no cotangent at all), and per flight (a seed shared
    # by the batch would carry flight 0's NaN into every column)
    assert np.all(np.isnan(ct_g[:, 0])) and np.all(ct_g[:, 1:] == 0)
