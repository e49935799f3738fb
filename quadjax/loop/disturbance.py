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

from quadjax._base import layout, rng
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
    gust_init, gust, sensor = _normals(keys, n=n if config.wind else None, m=m, dtype=dtype)
    return Disturbance(gust_init, gust, sensor, factors)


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


def from_arrays(leaves) -> Disturbance:
    """The disturbance of a worst.npz's arrays (a mapping of leaf names; an absent normals
    leaf is None, the factors are required)."""
    if "factors" not in leaves:
        fail("disturbance.factors", None, "the flight's (4,) factors")
    return Disturbance(leaves.get("gust_init"), leaves.get("gust"), leaves.get("sensor"),
                       leaves["factors"])  # fmt: skip


def normals(d: Disturbance) -> list:
    """The standard-normal leaves (gust_init, gust, sensor) that are present."""
    return [x for x in (d.gust_init, d.gust, d.sensor) if x is not None]


def norm(d: Disturbance) -> jax.Array:
    """Per flight (batch shape): the Euclidean norm of all its standard normals together."""
    batch = d.batch_shape
    sq = [jnp.sum(x.reshape((-1, *batch)) ** 2, axis=0) for x in normals(d)]
    return jnp.sqrt(sum(sq)) if sq else jnp.zeros(batch, d.factors.dtype)


def take(d: Disturbance, i) -> Disturbance:
    """Flight(s) ``i`` of a batch with one batch axis (an int gives one flight, shape (); an
    array of ints, those flights), in one compiled program (:func:`quadjax._base.layout.take_last`)."""
    return layout.take_last(d, i)


def stack(ds) -> Disturbance:
    """Single flights (batch shape ()) as one batch, along a new last axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=-1), *ds)


# -- noise sources: where a rollout gets its normals ------------------------------------


class Drawn:
    """The noise of flights with keys ``key`` (typed, batch shape ``key.shape``): each block's
    gust and sensor normals drawn by counter hashing from the keys and the block's first
    step, inside the loop. The other source, :class:`Given`, has the same methods."""

    can_stop = True  # its blocks need no precomputed inputs, so a while loop can run them

    def __init__(self, key, params: Params, config: SimConfig, dtype):
        self.key, self.dtype = key, dtype
        self.hold = sensors.hold_steps(params.realism.sensor_period, config.dt)
        self.gust_keys = wind.noise_keys(key) if config.wind else None
        self.sensor_keys = sensors.noise_keys(key) if config.sensor_noise else None
        self.config = config

    def gust_init(self, model):
        """The gust filter's initial state (None without wind)."""
        return wind.init(model, self.key) if self.config.wind else None

    def scan_inputs(self, n_blocks: int, block: int):
        """What the block scan scans over (None: the blocks draw their own)."""
        return None

    def block(self, xs, k, length: int):
        """The gust and sensor normals of steps ``k .. k + length`` (``xs``: this block's
        scan input)."""
        return self.steps(k, length)

    def steps(self, k, length: int):
        gust = None if self.gust_keys is None else wind.block_noise(
            self.gust_keys, k, length, self.dtype)  # fmt: skip
        sensor = None if self.sensor_keys is None else sensors.block_noise(
            self.sensor_keys, k, length, self.hold, self.dtype)  # fmt: skip
        return gust, sensor

    def after_end(self, k, batch):
        """The normals a sample read after the last step sees (the step's noise is unused)."""
        return jax.tree_util.tree_map(lambda x: x[0], self.steps(k, 1))


class Given:
    """The noise of a :class:`Disturbance`: its per-step normals sliced by step, the held
    sensor samples repeated for their steps; the block scan scans over them."""

    can_stop = False

    def __init__(self, d: Disturbance, params: Params, config: SimConfig, dtype):
        self.d, self.dtype, self.config = d, dtype, config
        self.hold = sensors.hold_steps(params.realism.sensor_period, config.dt)

    def gust_init(self, model):
        return wind.init_from_normals(model, self.d.gust_init) if self.config.wind else None

    def steps(self, start: int, length: int):
        d = self.d
        gust = None if d.gust is None else d.gust[start : start + length]
        sensor = None if d.sensor is None else d.sensor[(start + jnp.arange(length)) // self.hold]
        return gust, sensor

    def scan_inputs(self, n_blocks: int, block: int):
        blocks = lambda x: x.reshape((n_blocks, block) + x.shape[1:])  # noqa: E731
        return jax.tree_util.tree_map(blocks, self.steps(0, n_blocks * block))

    def block(self, xs, k, length: int):
        return xs

    def after_end(self, k, batch):
        zeros = lambda leaf, n: None if leaf is None else layout.zeros((n,), batch, self.dtype)  # noqa: E731
        return zeros(self.d.gust, wind.N_STATES), zeros(self.d.sensor, sensors.N_CHANNELS)


def source(key, params: Params, config: SimConfig, dtype):
    """The noise source of a rollout's ``key``: :class:`Given` for a :class:`Disturbance`,
    :class:`Drawn` for keys."""
    if isinstance(key, Disturbance):
        return Given(key, params, config, dtype)
    return Drawn(rng.as_key(key), params, config, dtype)
