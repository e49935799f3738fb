import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.models import observer, plant
from quadjax.models.observer import ObserverInputs
from quadjax.params import Gains, ObserverXY, Params, PhysParams, SimConfig, as_arrays


def test_observer_error_follows_analytic_second_order_response():
    """Exact model, level hover: the z estimation error obeys e'' + k1 e' + k2 e = 0, i.e.
    (1 - 4 t) exp(-4 t) for k1 = 8, k2 = 16, e(0) = 1, e'(0) = -k1 e(0)."""
    with jax.enable_x64(True):
        p = as_arrays(PhysParams())
        g = as_arrays(Gains())
        f = plant.hover_forces(p)
        u, gyro = plant.mixing(f), 0.0
        dt = 1e-4
        pp, cfg = Params(nominal=p, gains=g), SimConfig(dt=dt)
        x = plant.PlantState(jnp.asarray([0, 0, 0, 1.0, 0, 0]), jnp.zeros(6))
        xh = observer.ObserverState(jnp.asarray([0, 0, 0, 2.0, 0, 0]), jnp.zeros(6))
        zero = jnp.zeros(6)

        def body(c, _):
            x, xh = c
            xh = observer.step(xh, ObserverInputs(x.x1, u, gyro, jnp.zeros(2)), pp, cfg)[0]
            x = plant.step(x, plant.PlantInputs(u, gyro, zero, zero), p, cfg)[0]
            return (x, xh), xh.x1hat[3] - x.x1[3]

        _, e = jax.lax.scan(body, (x, xh), None, length=40000)
        t = dt * np.arange(1, 40001)
        np.testing.assert_allclose(e, (1 - 4 * t) * np.exp(-4 * t), atol=2e-3)
        assert abs(float(e[-1])) < 1e-5


@pytest.mark.parametrize("form", list(ObserverXY))
def test_observer_converges_in_a_tumbling_flight(form):
    """Exact model, all six channels moving and coupled: estimates converge to the truth.
    In the paper's form the x, y channels are exact when u5, u6 are the true x, y
    accelerations (what the position loops ask for when the attitude follows)."""
    with jax.enable_x64(True):
        p = as_arrays(PhysParams())
        g = as_arrays(Gains())
        f = jnp.asarray([1.2, 1.18, 1.21, 1.2])
        u = plant.mixing(f)
        gyro = plant.gyro_speed(plant.rotor_speeds(f, p.b))
        dt = 1e-3
        pp, cfg = Params(nominal=p, gains=g), SimConfig(dt=dt)
        x = plant.PlantState(
            jnp.asarray([0.05, -0.02, 0.1, 1.0, 0, 0]), jnp.asarray([0.1, 0, 0.2, 0, 0.1, 0])
        )
        xh = observer.ObserverState(jnp.asarray([0, 0, 0.179, 2.0, 0.3, -0.2]), jnp.zeros(6))
        zero = jnp.zeros(6)

        def body(c, _):
            x, xh = c
            u_xy = plant.acceleration(x.x1, x.x2, u, gyro, p)[4:]
            xh = observer.step(
                xh, ObserverInputs(x.x1, u, gyro, u_xy), pp, cfg.replace(observer_xy=form)
            )[0]
            x = plant.step(x, plant.PlantInputs(u, gyro, zero, zero), p, cfg)[0]
            return (x, xh), None

        (x, xh), _ = jax.lax.scan(body, (x, xh), None, length=8000)
        np.testing.assert_allclose(xh.x1hat, x.x1, atol=1e-6)
        np.testing.assert_allclose(xh.x2hat, x.x2, atol=1e-5)


def test_observer_xy_channels_integrate_the_virtual_controls():
    """docs/modelling.md §3, paper Eq 37 with f5 = f6 = 0, g5 = g6 = 1: one step moves x2hat_x, x2hat_y by
    dt (u5 + k2 e) and u6 likewise, whatever the estimated attitude and thrust; the
    "thrust" option uses (u4/m)(C S C + S S) at the estimated attitude instead."""
    with jax.enable_x64(True):
        p = as_arrays(PhysParams())
        g = as_arrays(Gains())
        dt = 1e-3
        u = jnp.asarray([0.1, -0.05, 0.02, 6.0])  # strong thrust
        xh = observer.ObserverState(
            jnp.asarray([0.3, -0.4, 0.7, 1.0, 0.2, -0.1]), jnp.asarray([0, 0, 0, 0, 0.5, -0.3])
        )
        y = jnp.asarray([0.3, -0.4, 0.7, 1.0, 0.25, -0.12])
        u_xy = jnp.asarray([1.7, -2.3])
        e = y - xh.x1hat
        pp, cfg = Params(nominal=p, gains=g), SimConfig(dt=dt)
        nxt, _ = observer.step(xh, ObserverInputs(y, u, 0.0, u_xy), pp, cfg)
        np.testing.assert_allclose(
            nxt.x2hat[4:], xh.x2hat[4:] + dt * (u_xy + g.k2[4:] * e[4:]), rtol=1e-14
        )
        # the attitude and z channels keep the nominal model with the realised inputs
        acc = plant.acceleration(xh.x1hat, xh.x2hat, u, 0.0, p)
        np.testing.assert_allclose(nxt.x2hat[:4], xh.x2hat[:4] + dt * (acc[:4] + g.k2[:4] * e[:4]))
        # the thrust reading differs, and by the thrust expression
        thr, _ = observer.step(
            xh, ObserverInputs(y, u, 0.0, u_xy), pp, cfg.replace(observer_xy=ObserverXY.THRUST)
        )
        np.testing.assert_allclose(thr.x2hat[4:], xh.x2hat[4:] + dt * (acc[4:] + g.k2[4:] * e[4:]))
        assert np.all(np.abs(np.asarray(thr.x2hat[4:] - nxt.x2hat[4:])) > 1e-3)
        np.testing.assert_array_equal(thr.x1hat, nxt.x1hat)
