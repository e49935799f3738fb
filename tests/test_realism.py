"""Sensor noise and rotor lag (SimConfig.sensor_noise, SimConfig.rotor_lag): off by
default, exact limits, the analytic lag response, the observer's analytic noise variance,
and draws that depend on (seed, index, step) alone."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import quadjax
from quadjax._base.validation import ValidationError
from quadjax.app.cli import main
from quadjax.loop.closed_loop import rollout
from quadjax.models import observer, plant, sensors
from quadjax.models.observer import ObserverInputs
from quadjax.params import Gains, Params, PhysParams, Realism, SimConfig, as_arrays


def _metrics(flight):
    s = flight.summary()
    return np.array([s[k] for k in ("rms_x", "rms_y", "rms_z", "energy_j")])


def test_zero_noise_and_instant_rotors_are_the_paper_loop():
    """std = 0 measures the true pose exactly; tau -> 0 realises the commanded forces."""
    base = _metrics(quadjax.simulate(2, duration=3, seed=5))
    zero = Realism(sensor_std=np.zeros(6), rotor_tau=1e-7)
    on = quadjax.simulate(2, duration=3, seed=5, sensor_noise=True, rotor_lag=True,
                          params=quadjax.get_scenario(2).params._replace(realism=zero))  # fmt: skip
    np.testing.assert_allclose(_metrics(on), base, rtol=1e-5)
    noisy = _metrics(quadjax.simulate(2, duration=3, seed=5, sensor_noise=True))
    assert not np.allclose(noisy, base, rtol=1e-6)  # the default noise does reach the loop


def test_lag_step_response_is_the_exact_first_order_solution():
    """A held command from 0: F_k = F_cmd (1 - exp(-(k + 1) dt / tau)) at every dt."""
    with jax.enable_x64(True):
        tau, cmd = 0.025, jnp.full(4, 2.0)
        for dt in (1e-3, 5e-3):
            n = int(0.2 / dt)
            _, f = jax.lax.scan(
                lambda x, _: (plant.lag_forces(x, cmd, tau, dt),) * 2, jnp.zeros(4), None, n
            )
            t = dt * np.arange(1, n + 1)
            np.testing.assert_allclose(f[:, 0], 2.0 * (1 - np.exp(-t / tau)), rtol=1e-12)


def test_observer_variance_under_sensor_noise_matches_the_lyapunov_solution():
    """A still vehicle measured with white noise of std s: the x channel's estimation error
    is the linear system e' = A e + B s n, whose stationary covariance solves the discrete
    Lyapunov equation P = A P A^T + s^2 B B^T (paper's x form, f = 0, g = 1, u5 = 0)."""
    dt, k1, k2, std, flights, steps = 1e-3, 8.0, 16.0, 0.05, 512, 6000
    g = as_arrays(Gains())
    pp, cfg = Params(nominal=as_arrays(PhysParams()), gains=g), SimConfig(dt=dt)
    u = plant.mixing(plant.hover_forces(pp.nominal))
    keys = sensors.noise_keys(jax.random.split(jax.random.key(3), flights))
    sigma = jnp.asarray([0, 0, 0, 0, std, 0])[:, None]
    x1 = jnp.zeros((6, flights)).at[3].set(1.0)
    lift = lambda a: jnp.broadcast_to(a[:, None], (a.shape[0], flights))  # noqa: E731
    gl = g._replace(k1=lift(g.k1), k2=lift(g.k2))

    def body(xh, k):
        y = sensors.measure(x1, sigma, sensors.block_noise(keys, k, 1)[0])
        xh = observer.step(xh, ObserverInputs(y, lift(u), 0.0, jnp.zeros((2, flights))),
                           pp._replace(gains=gl), cfg)[0]  # fmt: skip
        return xh, (xh.x1hat[4], xh.x2hat[4])

    xh0 = observer.ObserverState(x1, jnp.zeros((6, flights)))
    _, (e1, e2) = jax.lax.scan(body, xh0, jnp.arange(steps))
    a = np.array([[1 - dt * k1, dt], [-dt * k2, 1.0]])
    b = np.array([[dt * k1], [dt * k2]])
    p = scipy.linalg.solve_discrete_lyapunov(a, std**2 * b @ b.T)
    tail = slice(steps // 2, None)  # after the start transient (time constant 0.25 s)
    np.testing.assert_allclose(np.var(np.asarray(e1[tail])), p[0, 0], rtol=0.06)
    np.testing.assert_allclose(np.var(np.asarray(e2[tail])), p[1, 1], rtol=0.06)


def test_sensor_noise_is_white_unit_and_a_function_of_key_and_step():
    keys = sensors.noise_keys(jax.random.split(jax.random.key(0), 64))
    n = np.asarray(sensors.block_noise(keys, 0, 2000))  # (2000, 6, 64)
    np.testing.assert_allclose(n.std(axis=(0, 2)), 1.0, atol=0.02)
    np.testing.assert_allclose(n.mean(axis=(0, 2)), 0.0, atol=0.02)
    lag1 = np.mean(n[1:] * n[:-1])
    cross = np.mean(n[:, 0] * n[:, 3])
    assert abs(lag1) < 0.01 and abs(cross) < 0.01
    # a later block starting at step 700 draws the same normals as the long block there
    np.testing.assert_array_equal(np.asarray(sensors.block_noise(keys[5:7], 700, 3)),
                                  n[700:703, :, 5:7])  # fmt: skip


def test_held_noise_changes_once_per_sensor_period():
    keys = sensors.noise_keys(jax.random.split(jax.random.key(1), 4))
    h = int(sensors.hold_steps(0.01, 1e-3))
    n = np.asarray(sensors.block_noise(keys, 0, 60, h))  # (60, 6, 4)
    assert h == 10
    for j in range(6):
        block = n[10 * j : 10 * (j + 1)]
        np.testing.assert_array_equal(block, np.broadcast_to(block[:1], block.shape))
    assert not np.any(n[9] == n[10])
    np.testing.assert_array_equal(n[::10], np.asarray(sensors.block_noise(keys, 0, 6)))
    assert int(sensors.hold_steps(1e-4, 1e-3)) == 1  # faster than the step: every step


def test_a_batch_flies_each_flights_own_noise_and_lag():
    sc = quadjax.build(2, duration=1.0, record_every=0, sensor_noise=True, rotor_lag=True)
    keys = jax.random.split(jax.random.key(11), 3)
    p = as_arrays(sc.params)
    _, _, batch = rollout(p, keys, sc.ref_fn, sc.config)
    for i in range(3):
        _, _, one = rollout(p, keys[i], sc.ref_fn, sc.config)
        np.testing.assert_allclose(batch.rms_x[i], one.rms_x, rtol=2e-5)
        np.testing.assert_allclose(batch.energy_j[i], one.energy_j, rtol=2e-5)


@pytest.mark.parametrize(
    "bad",
    [Realism(sensor_std=np.ones(5)), Realism(sensor_std=-np.ones(6)), Realism(rotor_tau=0.0)],
)
def test_bad_realism_names_the_field(bad):
    with pytest.raises(ValidationError, match="realism"):
        quadjax.build(1, params=quadjax.get_scenario(1).params._replace(realism=bad))


def test_cli_noise_file_errors_exit_2_in_one_line(tmp_path, capsys):
    f = tmp_path / "noise.json"
    g = tmp_path / "ok.json"
    g.write_text('{"x": 0.02, "period": 0.005}')
    from quadjax.app import inputs

    r = inputs.load_sensor_noise(g)
    assert r.sensor_std[4] == 0.02 and r.sensor_std[0] == 0.017 and r.sensor_period == 0.005
    f.write_text('{"x": 0.02, "q": 1}')
    assert main(["simulate", "--sensor-noise", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'q'" in err[0]
    assert main(["simulate", "--rotor-tau", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--rotor-tau" in capsys.readouterr().err
