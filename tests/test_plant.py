import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.models import plant
from quadjax.params import Integrator, PhysParams, Saturation, SimConfig, as_arrays


def test_mixing_round_trip():
    rng = np.random.default_rng(0)
    f = jnp.asarray(rng.uniform(0, 8, size=(4, 100)), jnp.float32)  # (4, batch)
    np.testing.assert_allclose(plant.inverse_mixing(plant.mixing(f)), f, atol=1e-5)
    u = jnp.asarray(rng.normal(size=(4, 100)), jnp.float32)
    np.testing.assert_allclose(plant.mixing(plant.inverse_mixing(u)), u, atol=1e-5)


def test_hover_is_an_equilibrium():
    p = as_arrays(PhysParams())
    f = plant.hover_forces(p)
    u = plant.mixing(f)
    gyro = plant.gyro_speed(plant.rotor_speeds(f, p.b))
    x1 = jnp.asarray([0.0, 0.0, 0.3, 2.0, 1.0, -1.0])
    x2 = jnp.zeros(6)
    np.testing.assert_allclose(plant.acceleration(x1, x2, u, gyro, p), 0.0, atol=1e-5)
    assert abs(float(gyro)) < 1e-3  # balanced rotors: no gyroscopic speed
    s = plant.PlantState(x1, x2)
    zero = jnp.zeros(6)
    for integrator in Integrator:
        s2 = jax.lax.fori_loop(
            0,
            2000,
            lambda _, s: plant.step(
                s,
                plant.PlantInputs(u, gyro, zero, zero),
                p,
                SimConfig(dt=1e-3, integrator=integrator),
            )[0],
            s,
        )
        np.testing.assert_allclose(s2.x1, x1, atol=1e-4)
        np.testing.assert_allclose(s2.x2, 0.0, atol=1e-4)


def test_hover_power_matches_paper():
    # paper Fig. 9 / docs/modelling.md §5: hover power about 10.3 W at rotor speeds about 200 rad/s
    p = as_arrays(PhysParams())
    w = plant.rotor_speeds(plant.hover_forces(p), p.b)
    assert np.allclose(w, 200.0, rtol=0.01)
    assert abs(float(plant.rotor_power(w, p.d)) - 10.3) < 0.1


def test_saturation_modes():
    f = jnp.linspace(-3, 11, 300)
    hard = plant.saturate(f, 8.0, Saturation.HARD)
    smooth = plant.saturate(f, 8.0, Saturation.SMOOTH, 20.0)
    assert float(hard.min()) == 0.0 and float(hard.max()) == 8.0
    assert float(jnp.max(jnp.abs(hard - smooth))) <= np.log(2) / 20 + 1e-6
    g = jax.vmap(jax.grad(lambda x: plant.saturate(x, 8.0, Saturation.SMOOTH, 20.0)))(f)
    inside = (f > -0.5) & (f < 8.5)
    assert bool(jnp.all(g[inside] > 0)) and bool(jnp.all((g >= 0) & (g <= 1.0 + 1e-6)))


def test_rotor_speed_gradient_is_finite_at_zero_force():
    p = PhysParams()
    for mode in Saturation:

        def power(u):
            f = plant.saturate(plant.inverse_mixing(u), 8.0, mode)
            return plant.rotor_power(plant.rotor_speeds(f, p.b), p.d)

        # u4 = 0: every rotor is at (or clipped to) zero force
        g = jax.grad(power)(jnp.asarray([0.5, -0.5, 0.1, 0.0]))
        assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.parametrize("integrator,order", [(Integrator.EULER, 1), (Integrator.RK4, 4)])
def test_integrator_convergence_order(integrator, order):
    """Open-loop tumbling flight (gyroscopic and attitude coupling): error ~ dt^order."""
    with jax.enable_x64(True):
        p = as_arrays(PhysParams(ix=0.003, iy=0.005))
        f = jnp.asarray([1.3, 1.0, 1.2, 1.25])
        u = plant.mixing(f)
        gyro = plant.gyro_speed(plant.rotor_speeds(f, p.b))
        s0 = plant.PlantState(
            jnp.asarray([0.1, -0.1, 0.2, 1.0, 0.0, 0.0]), jnp.asarray([0.5, 0.3, -0.4, 0, 0, 0.0])
        )
        zero = jnp.zeros(6)

        def run(dt):
            n = int(round(0.5 / dt))
            return jax.lax.fori_loop(
                0,
                n,
                lambda _, s: plant.step(
                    s,
                    plant.PlantInputs(u, gyro, zero, zero),
                    p,
                    SimConfig(dt=dt, integrator=integrator),
                )[0],
                s0,
            )

        ref = run(1e-4 if order == 4 else 1e-5)
        errs = [float(jnp.max(jnp.abs(run(dt).x1 - ref.x1))) for dt in (0.02, 0.01)]
        rate = np.log2(errs[0] / errs[1])
        assert abs(rate - order) < 0.3, (errs, rate)
