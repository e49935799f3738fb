import jax
import jax.numpy as jnp
import numpy as np

from quadjax import observer, plant
from quadjax.params import Gains, Integrator, PhysParams, as_arrays


def test_observer_error_follows_analytic_second_order_response():
    """Exact model, level hover: the z estimation error obeys e'' + k1 e' + k2 e = 0, i.e.
    (1 - 4 t) exp(-4 t) for k1 = 8, k2 = 16, e(0) = 1, e'(0) = -k1 e(0)."""
    with jax.enable_x64(True):
        p = as_arrays(PhysParams())
        g = as_arrays(Gains())
        f = plant.hover_forces(p)
        u, gyro = plant.mixing(f), 0.0
        dt = 1e-4
        x = plant.PlantState(jnp.asarray([0, 0, 0, 1.0, 0, 0]), jnp.zeros(6))
        xh = observer.ObserverState(jnp.asarray([0, 0, 0, 2.0, 0, 0]), jnp.zeros(6))
        zero = jnp.zeros(6)

        def body(c, _):
            x, xh = c
            xh = observer.step(xh, x.x1, u, gyro, p, g.k1, g.k2, dt)
            x = plant.step(x, u, gyro, p, dt, Integrator.EULER, zero, zero)
            return (x, xh), xh.x1hat[3] - x.x1[3]

        _, e = jax.lax.scan(body, (x, xh), None, length=40000)
        t = dt * np.arange(1, 40001)
        np.testing.assert_allclose(e, (1 - 4 * t) * np.exp(-4 * t), atol=2e-3)
        assert abs(float(e[-1])) < 1e-5


def test_observer_converges_in_a_tumbling_flight():
    """Exact model, all six channels moving and coupled: estimates converge to the truth."""
    with jax.enable_x64(True):
        p = as_arrays(PhysParams())
        g = as_arrays(Gains())
        f = jnp.asarray([1.2, 1.18, 1.21, 1.2])
        u = plant.mixing(f)
        gyro = plant.gyro_speed(plant.rotor_speeds(f, p.b))
        dt = 1e-3
        x = plant.PlantState(
            jnp.asarray([0.05, -0.02, 0.1, 1.0, 0, 0]), jnp.asarray([0.1, 0, 0.2, 0, 0.1, 0])
        )
        xh = observer.ObserverState(jnp.asarray([0, 0, 0.179, 2.0, 0.3, -0.2]), jnp.zeros(6))
        zero = jnp.zeros(6)

        def body(c, _):
            x, xh = c
            xh = observer.step(xh, x.x1, u, gyro, p, g.k1, g.k2, dt)
            x = plant.step(x, u, gyro, p, dt, Integrator.EULER, zero, zero)
            return (x, xh), None

        (x, xh), _ = jax.lax.scan(body, (x, xh), None, length=8000)
        np.testing.assert_allclose(xh.x1hat, x.x1, atol=1e-6)
        np.testing.assert_allclose(xh.x2hat, x.x2, atol=1e-5)
