r"""A flight's random inputs as one explicit, differentiable pytree.

Every random thing a flight meets is a standard-normal vector or a perturbation factor:

- the gust filter's initial state is :math:`x_0 = L_\infty u_0` (:math:`L_\infty` the
  Cholesky factor of the filter's stationary covariance), :math:`u_0 \sim N(0, I_5)`;
- step :math:`k` drives the filter with :math:`u_k \sim N(0, I_5)` (Dryden, :mod:`quadjax.models.wind`);
- the sensor's sample :math:`j`, held for ``hold`` steps, is ``std * s_j`` with
  :math:`s_j \sim N(0, I_6)` (:mod:`quadjax.models.sensors`);
- the plant's inertia (x, y, z) and mass are the nominal's times four factors (uniform in
  the sweep's box).

:class:`Disturbance` holds them, batch last like every array of the loop, and
:func:`~quadjax.loop.closed_loop.rollout` flies one given in place of keys, so gradients reach
every leaf (a worst-case search, :mod:`quadjax.analysis.falsification`). :func:`draw` is the one map
from keys to it: ``rollout(params, draw(keys, factors, ...))`` flies exactly the numbers of
``rollout(perturb(params, factors), keys)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import rng
from quadjax._base.compiling import jit
from quadjax._base.validation import fail
from quadjax.models import sensors, wind
from quadjax.params import Params, SimConfig


class Disturbance(NamedTuple):
    """A batch of flights' random inputs (``*batch`` the flights' batch shape)."""

    gust_init: jax.Array | None  # (5, *batch) unit normals of the gust filter's initial state
    gust: jax.Array | None  # (n_steps, 5, *batch) unit normals driving the filter, per step
    sensor: jax.Array | None  # (n_samples, 6, *batch) unit normals of the held sensor noise
    factors: jax.Array  # (4, *batch) inertia x, y, z and mass factors (1: the nominal)

    @property
    def batch_shape(self) -> tuple:
        return tuple(self.factors.shape[1:])


def sensor_hold(params: Params, config: SimConfig) -> int:
    """Steps a sensor sample is held (:func:`quadjax.models.sensors.hold_steps`), as a Python int:
    it sets the shape of :attr:`Disturbance.sensor`, so ``params`` must be concrete."""
    return int(sensors.hold_steps(params.realism.sensor_period, config.dt))


def sensor_samples(n_steps: int, hold: int) -> int:
    """Held sensor samples a flight of ``n_steps`` uses: ``ceil(n_steps / hold)``."""
    return math.ceil(n_steps / hold)


def draw(keys, factors, params: Params, config: SimConfig) -> Disturbance:
    """The disturbance of the flights with gust keys ``keys`` (typed or raw, batch shape
    ``keys.shape``) and perturbation ``factors`` (4, *batch): the normals the rollout would
    draw from the keys, all at once."""
    keys = rng.as_key(keys)
    dtype = jnp.result_type(float)
    factors = jnp.asarray(factors, dtype)
    if factors.shape != (4, *keys.shape):
        fail("factors", factors.shape, f"shape (4, *keys.shape) = {(4, *keys.shape)}")
    n = config.n_steps
    m = sensor_samples(n, sensor_hold(params, config)) if config.sensor_noise else None
    return Disturbance(*_normals(keys, n=n if config.wind else None, m=m, dtype=dtype), factors)


@jit(static_argnames=("n", "m", "dtype"))
def _normals(keys, *, n, m, dtype):
    """The gust's initial and per-step normals (``n`` steps, None: no wind) and the sensor's
    (``m`` samples, None: no noise), in one compiled program: op by op, each of the hash's
    few dozen operations would compile on its own the first time (seconds in all)."""
    gust_init = gust = sensor = None
    if n is not None:
        gust_init = rng.normal(rng.fold_in(keys, 0), wind.N_STATES, dtype)
        gust = wind.block_noise(wind.noise_keys(keys), 0, n, dtype)
    if m is not None:
        sensor = rng.block_normals(sensors.noise_keys(keys), 0, m, sensors.N_CHANNELS, dtype)
    return gust_init, gust, sensor


def zeros(params: Params, config: SimConfig, batch_shape=()) -> Disturbance:
    """No gust, no sensor noise, the nominal plant: the origin of the search space."""
    dtype = jnp.result_type(float)
    z = lambda *core: jnp.zeros(core + tuple(batch_shape), dtype)  # noqa: E731
    n = config.n_steps
    return Disturbance(
        z(wind.N_STATES) if config.wind else None,
        z(n, wind.N_STATES) if config.wind else None,
        z(sensor_samples(n, sensor_hold(params, config)), sensors.N_CHANNELS)
        if config.sensor_noise
        else None,
        jnp.ones((4, *batch_shape), dtype),
    )


def check(d: Disturbance, params: Params, config: SimConfig):
    """The leaves' shapes against ``config`` (steps, options) and ``params`` (the sensor's
    hold), each error naming the leaf."""
    if not isinstance(d, Disturbance):
        fail("disturbance", type(d).__name__, "a quadjax.loop.disturbance.Disturbance")
    batch = tuple(np.shape(d.factors)[1:])
    if np.shape(d.factors)[:1] != (4,):
        fail("disturbance.factors", np.shape(d.factors), "shape (4, *batch)")
    want = {
        "gust_init": (wind.N_STATES, *batch) if config.wind else None,
        "gust": (config.n_steps, wind.N_STATES, *batch) if config.wind else None,
        "sensor": (
            sensor_samples(config.n_steps, sensor_hold(params, config)),
            sensors.N_CHANNELS,
            *batch,
        )
        if config.sensor_noise
        else None,
    }
    for name, shape in want.items():
        leaf = getattr(d, name)
        got = None if leaf is None else tuple(np.shape(leaf))
        if got != shape:
            fail(f"disturbance.{name}", got, "None (the option is off)" if shape is None
                 else f"shape {shape}")  # fmt: skip


def perturb(params: Params, factors) -> Params:
    """Plant parameters scaled by the factors (4, *batch): the plant's inertia and mass get
    the batch shape, the controller keeps the nominal."""
    p = params.plant
    plant = p._replace(
        ix=p.ix * factors[0], iy=p.iy * factors[1], iz=p.iz * factors[2], m=p.m * factors[3]
    )
    return params._replace(plant=plant)


def normals(d: Disturbance) -> list:
    """The standard-normal leaves (gust_init, gust, sensor) that are present."""
    return [x for x in (d.gust_init, d.gust, d.sensor) if x is not None]


def norm(d: Disturbance) -> jax.Array:
    """Per flight (batch shape): the Euclidean norm of all its standard normals together."""
    batch = d.batch_shape
    sq = [jnp.sum(x.reshape((-1, *batch)) ** 2, axis=0) for x in normals(d)]
    return jnp.sqrt(sum(sq)) if sq else jnp.zeros(batch, d.factors.dtype)


def take(d: Disturbance, i) -> Disturbance:
    """Flight(s) ``i`` of a batch with one batch axis (an int gives one flight, shape ())."""
    return jax.tree_util.tree_map(lambda x: x[..., i], d)


def stack(ds) -> Disturbance:
    """Single flights (batch shape ()) as one batch, along a new last axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=-1), *ds)
