r"""The closed loop: one step that wires the parts, one block-scan rollout.

Every part of the loop has the same step shape, ``step(state, inputs, params, config) ->
(state, outputs)`` with small named input tuples: the controller
(:mod:`quadjax.models.controllers`, picked by ``SimConfig.controller``), the plant, the observer,
the battery and the gust filter. One closed-loop step at time :math:`t_k = k\,dt`
(:func:`step`):

1. reference :math:`(x_d, y_d, z_d, \psi_d)` and its rate (``jax.jvp``);
2. controller on the observer's estimates -> commanded :math:`u` and the virtual
   :math:`(u_5, u_6)`;
3. inverse mixing, rotor saturation (optionally with the battery's voltage sag), optionally
   the first-order rotor lag (``SimConfig.rotor_lag``, :func:`quadjax.models.plant.lag_forces`;
   the forces start at hover, :math:`m g / 4`), realised :math:`u`, rotor speeds, power;
4. gust (Dryden filter state) -> disturbance;
5. plant, observer (measurement :math:`y = x_1(t_k)`, plus Gaussian noise held at the
   sensor's rate with ``SimConfig.sensor_noise``, :mod:`quadjax.models.sensors`), battery and gust
   filter advance.

It returns the next state and the :class:`Sample` of the instant :math:`t_k`; the metrics
(:mod:`quadjax.loop.metrics`) accumulate from that sample in :func:`advance`, and the rollout
records every ``record_every``-th sample.

A rollout scans blocks of ``record_every`` steps (100 when nothing is recorded), records
one :class:`Sample` per block (plus the final state) and accumulates the metrics in the
carry, so memory is O(records), and O(1) when nothing is recorded. Each block is wrapped in
``jax.checkpoint`` when asked, so reverse-mode memory is O(blocks + block length). With a
``stop`` condition the blocks run in a ``while_loop`` until it holds (the flight-time run).

A trajectory whose state turns non-finite, leaves ``divergence_bound`` or flips (roll or
pitch beyond ``max_tilt``) is frozen at the start of the block in which that happened and
flagged (:func:`guard`); its metrics stay finite.

Batches (:mod:`quadjax._base.layout`): the rollout runs a batch of flights as one, every state
leaf components first and batch last. The batch shape is the shape of ``key`` (one typed
key per flight; ``()`` for a single flight); the plant, nominal and gains parameters may be
shared (their plain shapes) or per flight (the batch appended, as a sweep's perturbed
inertia). The step counter and the time are shared. The wind and battery parameters and
the reference's are shared by the batch.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import layout, rng
from quadjax._base.compiling import jit
from quadjax.loop import disturbance, metrics
from quadjax.loop.disturbance import Disturbance, perturb
from quadjax.loop.metrics import Metrics, t_window
from quadjax.models import battery, observer, plant, reference, sensors, wind
from quadjax.models.controllers import ControlInputs, get_controller
from quadjax.params import GustCoupling, Params, SimConfig, as_arrays

__all__ = ["Metrics", "Models", "Sample", "SimState", "block_length", "position_error", "rollout",
           "rollout_jit", "step", "t_window"]  # fmt: skip


class SimState(NamedTuple):
    k: jax.Array  # () int32 step index
    plant: plant.PlantState
    observer: observer.ObserverState
    controller: Any  # the controller's own state pytree
    wind: jax.Array  # (5, *batch) Dryden filter state
    rotors: jax.Array | None  # (4, *batch) rotor lag's realised forces of the last step [N]
    battery: battery.BatteryState
    acc: dict  # running values of quadjax.loop.metrics
    diverged: jax.Array  # batch, bool


class Sample(NamedTuple):
    """One recorded instant (the arrays of a :class:`Trajectory` have a leading time axis;
    a batch appends its axes to each, as everywhere: ``pos`` is ``(3, *batch)``)."""

    t: jax.Array  # () [s], shared by the batch
    pos: jax.Array  # (3,) true x, y, z [m]
    pos_ref: jax.Array  # (3,) desired x, y, z [m]
    att: jax.Array  # (3,) true phi, theta, psi [rad]
    att_ref: jax.Array  # (3,) phi_d, theta_d (unfiltered), psi_d [rad]
    pos_hat: jax.Array  # (3,) observer's x, y, z [m]
    att_hat: jax.Array  # (3,) observer's phi, theta, psi [rad]
    vel: jax.Array  # (3,) true x, y, z rates [m/s]
    forces: jax.Array  # (4,) realised rotor forces [N]
    power: jax.Array  # () rotor power [W]
    current: jax.Array  # () battery current [A]
    voltage: jax.Array  # () battery voltage [V]
    soc: jax.Array  # () state of charge [%]
    gust: jax.Array  # (3,) gust velocity x, y, z [m/s]


class Models(NamedTuple):
    """Quantities derived once per flight from the parameters (outside the scan)."""

    wind: wind.WindModel
    battery: battery.BatteryModel


def derive_models(params: Params, config: SimConfig) -> Models:
    return Models(
        wind.discretise(params.wind, config.dt),
        battery.derive(params.battery, config.battery_extraction),
    )


def init_state(params: Params, models: Models, w0, batch, config: SimConfig) -> SimState:
    """The state at t = 0 of a batch of flights (batch shape ``batch``) whose gust filters
    start at ``w0`` (5, *batch); the initial conditions are shared."""
    ic = params.init  # params conformed (conform_params)
    dtype = jnp.asarray(ic.x1).dtype
    f = lambda x: layout.broadcast(jnp.asarray(x, dtype), batch)  # noqa: E731
    if w0 is None:
        w0 = layout.zeros((wind.N_STATES,), batch, dtype)
    return SimState(
        jnp.zeros((), jnp.int32),
        plant.PlantState(f(ic.x1), f(ic.x2)),
        observer.ObserverState(f(ic.x1hat), f(ic.x2hat)),
        get_controller(config.controller).init(dtype, batch),
        w0,
        jnp.broadcast_to(plant.hover_forces(params.plant), (4,) + tuple(batch)).astype(dtype)
        if config.rotor_lag
        else None,
        battery.init(models.battery, batch),
        metrics.init(dtype, batch),
        jnp.zeros(batch, bool),
    )


def conform_params(params: Params, batch_shape: tuple) -> Params:
    """``params`` in the batch-last layout (:func:`quadjax._base.layout.conform`): the plant's and
    the nominal model's scalars and the gains' per-channel arrays lifted, or kept where they
    already carry the batch."""
    return params._replace(
        plant=layout.conform(params.plant, 0, batch_shape, "params.plant"),
        nominal=layout.conform(params.nominal, 0, batch_shape, "params.nominal"),
        gains=layout.conform(params.gains, 1, batch_shape, "params.gains"),
        realism=params.realism._replace(
            sensor_std=layout.lift(params.realism.sensor_std, len(batch_shape)),
            rotor_tau=layout.lift(params.realism.rotor_tau, len(batch_shape)),
            sensor_period=layout.lift(params.realism.sensor_period, len(batch_shape)),
        ),
    )


def _zxy(v):
    """(x, y, z, ...) -> (z, x, y): world axes to the subsystem order of the position loops."""
    return jnp.stack([v[2], v[0], v[1]])


def _xyz(v6):
    """The (x, y, z) entries of a 6-vector in subsystem order (phi, theta, psi, z, x, y)."""
    return jnp.stack([v6[4], v6[5], v6[3]])


def step(state: SimState, params: Params, models: Models, noise, ref_fn, config: SimConfig):
    """One closed-loop step (wiring only): returns ``(next_state, sample at t_k)``; the
    metrics' running values are left to :func:`advance`. ``params`` are conformed
    (:func:`conform_params`) and ``noise`` is the step's pair (gust normals (5, *batch),
    sensor normals (6, *batch)) (:func:`quadjax.models.wind.block_noise`,
    :func:`quadjax.models.sensors.block_noise`; each None where its option is off)."""
    gust_noise, sensor_noise = noise
    dtype = state.plant.x1.dtype
    batch = state.diverged.shape
    t, t_ref = _times(state, config)
    ref, ref_dot = reference.evaluate(ref_fn, t_ref, params.reference)  # (x, y, z, psi)
    ref_ddot = reference.acceleration(ref_fn, t_ref, params.reference)
    # evaluated once for the whole batch (the time is shared), then laid out per flight
    ref, ref_dot, ref_ddot = (layout.broadcast(r, batch) for r in (ref, ref_dot, ref_ddot))

    obs = state.observer
    ctrl_in = ControlInputs(
        obs.x1hat, obs.x2hat, _zxy(ref), _zxy(ref_dot), _zxy(ref_ddot), ref[3], ref_dot[3],
        ref_ddot[3], state.k == 0,
    )  # fmt: skip
    ctrl_next, ctrl = get_controller(config.controller).step(
        state.controller, ctrl_in, params, config
    )

    f_max = params.plant.f_max
    if config.voltage_sag:  # a tired pack loses thrust margin: F_max (V / V_full)^2, V <= V_full
        f_max = f_max * jnp.minimum(state.battery.voltage / models.battery.v_full, 1.0) ** 2
    forces = plant.saturate(
        plant.inverse_mixing(ctrl.u), f_max, config.saturation, config.smooth_sharpness
    )
    if config.rotor_lag:
        forces = plant.lag_forces(state.rotors, forces, params.realism.rotor_tau, config.dt)
    u = plant.mixing(forces)
    speeds = plant.rotor_speeds(forces, params.plant.b)
    gyro = plant.gyro_speed(speeds)
    power = plant.rotor_power(speeds, params.plant.d)

    zeros3 = layout.zeros((3,), batch, dtype)
    if config.wind:
        wind_next, g_xyz = wind.step(state.wind, wind.WindInputs(gust_noise), models.wind, config)
    else:
        wind_next, g_xyz = state.wind, zeros3
    g_zxy = _zxy(g_xyz)
    if GustCoupling(config.coupling) is GustCoupling.ACCELERATION:
        w_acc = jnp.concatenate([zeros3, params.wind.k_w * g_zxy])
        v_gust = layout.zeros((6,), batch, dtype)
    else:
        w_acc = layout.zeros((6,), batch, dtype)
        v_gust = jnp.concatenate([zeros3, g_zxy])

    plant_next, y = plant.step(
        state.plant, plant.PlantInputs(u, gyro, w_acc, v_gust), params.plant, config
    )
    y_meas = (
        y if sensor_noise is None else sensors.measure(y, params.realism.sensor_std, sensor_noise)
    )
    obs_next, _ = observer.step(
        obs, observer.ObserverInputs(y_meas, u, gyro, ctrl.u_xy), params, config
    )
    bat_next, current = battery.step(
        state.battery, battery.BatteryInputs(power), models.battery, config
    )

    nxt = SimState(
        state.k + 1, plant_next, obs_next, ctrl_next, wind_next,
        forces if config.rotor_lag else None, bat_next, state.acc, state.diverged,
    )  # fmt: skip
    sample = Sample(
        t, _xyz(y), ref[:3], y[:3], ctrl.att_d, _xyz(obs.x1hat), obs.x1hat[:3],
        _xyz(state.plant.x2), forces, power, current, state.battery.voltage,
        battery.soc(models.battery, state.battery.it), g_xyz,
    )  # fmt: skip
    return nxt, sample


def _times(state: SimState, config: SimConfig):
    """The step's time t_k and the reference's (t_k modulo a periodic reference's period)."""
    t = state.k.astype(state.plant.x1.dtype) * config.dt
    return t, (t if config.reference_period is None else jnp.mod(t, config.reference_period))


def position_error(state: SimState, params: Params, ref_fn, config: SimConfig) -> jax.Array:
    """Per flight (batch shape): the distance [m] from the true position to the desired one
    at the state's instant (``params`` conformed). A probe for :func:`rollout`."""
    ref, _ = reference.evaluate(ref_fn, _times(state, config)[1], params.reference)
    err = _xyz(state.plant.x1) - layout.broadcast(ref[:3], state.diverged.shape)
    return jnp.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)


def block_length(config: SimConfig) -> int:
    """Steps per block of the rollout's scan: ``record_every``, or 100 (at most the flight)
    when nothing is recorded."""
    return config.record_every if config.record_every > 0 else min(config.n_steps, 100)


def advance(state: SimState, params: Params, models: Models, noise, ref_fn, config: SimConfig):
    """:func:`step` plus the metrics' accumulation: ``(next_state, sample at t_k)``."""
    nxt, sample = step(state, params, models, noise, ref_fn, config)
    return nxt._replace(acc=metrics.accumulate(state.acc, sample, params, config)), sample


def guard(start: SimState, end: SimState, bound, max_tilt) -> SimState:
    """Divergence guard, applied once per block of steps (cheaper than per step).

    If ``end`` is non-finite, out of ``bound``, tilted past ``max_tilt`` in roll or pitch
    (the vehicle has flipped: Eq 18 never asks for more than 90 deg, and the loop does not
    recover), or the flight had already diverged, the trajectory is frozen at the block's
    start state and flagged; only the step counter moves on. So a diverged flight's metrics
    stay finite and it never touches the others.
    """
    diverged = start.diverged | ~_healthy(end, bound, max_tilt)
    frozen = jax.tree_util.tree_map(lambda new, old: layout.select(diverged, old, new), end, start)
    return frozen._replace(k=end.k, diverged=diverged)


def _healthy(s: SimState, bound, max_tilt) -> jax.Array:
    """Per flight (batch shape): plant, observer and every floating leaf of the
    controller's state finite and in bound, and the vehicle upright."""
    batch = s.diverged.shape
    leaves = [s.plant.x1, s.plant.x2, s.observer.x1hat, s.observer.x2hat] + [
        x for x in jax.tree_util.tree_leaves(s.controller) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    vals = jnp.concatenate([x.reshape((-1,) + batch) for x in leaves])
    upright = jnp.all(jnp.abs(s.plant.x1[:2]) < max_tilt, axis=0)
    return jnp.all(jnp.isfinite(vals) & (jnp.abs(vals) < bound), axis=0) & upright


def finalise(state: SimState, models: Models, config: SimConfig) -> Metrics:
    """The flight's :class:`~quadjax.loop.metrics.Metrics` from its running values."""
    return metrics.finalise(state.acc, state.battery, models.battery, state.diverged, config)


def _inexact(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _with_tangents(state, source, batch):
    """``state`` unchanged. Where any leaf of ``state`` or ``source`` (the rollout's
    parameters and given disturbance) is differentiated, every floating leaf of ``state``
    with the batch axes gets a tangent, an exact zero where it had none.

    Why: JAX linearises a scan by a fixpoint. It linearises the body, widens the set of
    carries with tangents by those that came out with one, and goes again until the set
    holds. A flight's initial state has no tangent in the tuned gains, and one block later
    nearly every leaf has one, so the block scan was linearised twice and the first pass
    thrown away. Seeded, it is linearised once: tracing a tuning gradient took 1.9 s
    instead of 2.9 s (docs/performance.md#linearise-once).

    The zero is ``0 *`` the sum of the sources' tangents, per flight: a source with the
    batch axes is summed over its other axes, a shared one whole. So a flight's seed reads
    only its own per-flight sources, and a non-finite cotangent of one flight's initial
    state cannot reach another flight's per-flight gradient (shared parameters sum every
    flight's cotangent in any case). Leaves without the batch axes (the step counter) are
    left as they are."""
    return state


@_with_tangents.defjvp
def _with_tangents_jvp(batch, primals, tangents):
    state, _ = primals
    state_dot, source_dot = tangents
    nb = len(batch)

    def per_flight_leaf(x):  # its last axes are the batch's
        return x.ndim >= nb and x.shape[x.ndim - nb :] == batch

    def per_flight(t):
        return jnp.sum(t, axis=tuple(range(t.ndim - nb))) if per_flight_leaf(t) else jnp.sum(t)

    dtype = jnp.result_type(float)
    total = jnp.zeros(batch, dtype)
    for t in jax.tree_util.tree_leaves(source_dot):
        if _inexact(t):
            total = total + per_flight(t).astype(dtype)
    seed = 0 * total

    def seeded(x, x_dot):
        if not (_inexact(x) and per_flight_leaf(x)):
            return x_dot
        return x_dot + seed.astype(x_dot.dtype)

    return state, jax.tree_util.tree_map(seeded, state, state_dot)


def rollout(
    params: Params,
    key,
    ref_fn,
    config: SimConfig,
    remat: bool = False,
    stop: Callable[[SimState], jax.Array] | None = None,
    probe: Callable[[SimState, Params], Any] | None = None,
):
    """Run one flight, or a batch of them: ``key`` is a typed key (one flight) or an array of
    them (a batch of that shape, see the module docstring); raw ``jax.random.PRNGKey`` keys
    (``uint32``, a last axis of 2) are accepted and give the same numbers
    (:func:`quadjax._base.rng.as_key`). Or ``key`` is a :class:`~quadjax.loop.disturbance.Disturbance`
    (batch shape that of its factors): the flights fly its normals and the plant its
    factors, and gradients reach every leaf; ``disturbance.draw(keys, factors, ...)`` gives
    exactly the numbers of ``rollout(perturb(params, factors), keys, ...)``. Returns
    ``(final_state, samples or None, metrics)``, each leaf with the batch axes last.

    ``samples`` has a leading axis of ``n_steps // record_every + 1`` (the last one is the
    final state) when ``config.record_every > 0``. With ``stop`` (a function of the state
    returning a bool per flight, checked after every block; needs ``record_every = 0``) each
    flight ends where it holds and the loop when all have; ``final_state.k`` is the steps
    flown by the longest and ``metrics`` count each flight's own. Pure and traceable: jit and
    grad it (grad without ``stop``).

    ``probe`` (with ``record_every = 0``): a function of the state and the conformed
    parameters, read at the start of every block of :func:`block_length` steps and at the
    end; the second output is then its values stacked on a leading axis (``n_blocks + 1``),
    a cheap record of a few quantities inside a rollout that records nothing else (the
    sweep's envelope, :func:`position_error`).
    """
    if stop is not None and config.record_every > 0:
        raise ValueError("a rollout with a stop condition records nothing: record_every = 0")
    if probe is not None and (config.record_every > 0 or stop is not None):
        raise ValueError("a probe needs record_every = 0 and no stop condition")
    given = isinstance(key, Disturbance)
    if given:
        batch, params = key.batch_shape, perturb(params, key.factors)
    else:
        batch = rng.as_key(key).shape
    models = derive_models(params, config)
    params = conform_params(params, batch)
    noise = disturbance.source(key, params, config, jnp.asarray(params.init.x1).dtype)
    if stop is not None and not noise.can_stop:
        raise ValueError("a rollout with a stop condition draws its noise from keys")
    state = init_state(params, models, noise.gust_init(models.wind), batch, config)
    # The gust filter is seeded from a given disturbance alone: nothing else reaches it (its
    # model is no function of a gain), and a zero tangent seeded from the gains would carry
    # its cotangent back through every step of a tuning gradient (4-5 % of its time).
    d = key if given else None
    w0 = state.wind
    state = _with_tangents(state._replace(wind=None), (params, d), batch)
    state = state._replace(wind=_with_tangents(w0, d, batch) if given else w0)
    loop = _Loop(params, models, ref_fn, config, noise, probe)
    state, samples, stopped = loop.blocks(state, stop, remat)
    state = loop.rest(state, stopped)
    if config.record_every > 0:  # the final sample reads the state alone
        _, last = step(state, params, models, noise.after_end(state.k, batch), ref_fn, config)
        samples = _append(samples, last)
    if probe is not None:
        samples = _append(samples, probe(state, params))
    return state, samples, finalise(state, models, config)


def _append(samples, last):
    """Records (a leading axis) with one more at the end."""
    return jax.tree_util.tree_map(lambda xs, x: jnp.concatenate([xs, x[None]]), samples, last)


class _Loop(NamedTuple):
    """A rollout's loops of steps: the blocks (scanned, or run until a stop condition) and
    the rest of the steps, the noise asked of one source (:mod:`quadjax.loop.disturbance`)."""

    params: Params
    models: Models
    ref_fn: Callable
    config: SimConfig
    noise: Any  # disturbance.Drawn or disturbance.Given
    probe: Callable | None

    def steps(self, s, xs, n: int):
        one = lambda s, inputs: advance(s, self.params, self.models, inputs, self.ref_fn,  # noqa: E731
                                        self.config)  # fmt: skip
        s_end, samples = jax.lax.scan(one, s, xs, length=n)
        return guard(s, s_end, self.config.divergence_bound, self.config.max_tilt), samples

    def run_block(self, s, xs=None):
        block = block_length(self.config)
        s_end, samples = self.steps(s, self.noise.block(xs, s.k, block), block)
        if self.probe is not None:
            return s_end, self.probe(s, self.params)
        if self.config.record_every > 0:
            return s_end, jax.tree_util.tree_map(lambda x: x[0], samples)
        return s_end, None

    def blocks(self, state, stop, remat: bool):
        """The whole blocks: ``(state, samples, stopped)``."""
        n_blocks = self.config.n_steps // block_length(self.config)
        run_block = jax.checkpoint(self.run_block) if remat else self.run_block
        if stop is None:
            xs = self.noise.scan_inputs(n_blocks, block_length(self.config))
            state, samples = jax.lax.scan(run_block, state, xs, length=n_blocks)
            return state, samples, jnp.zeros((), bool)

        def run_until(s):  # a flight that has stopped stays as it was; the counter moves on
            done, s_end = stop(s), run_block(s)[0]
            held = jax.tree_util.tree_map(lambda new, old: layout.select(done, old, new), s_end, s)
            return held._replace(k=s_end.k)

        end = n_blocks * block_length(self.config)
        state = jax.lax.while_loop(lambda s: (s.k < end) & ~jnp.all(stop(s)), run_until, state)
        return state, None, stop(state)

    def rest(self, state, stopped):
        """The steps after the last whole block (flights that stopped stay as they were)."""
        block = block_length(self.config)
        n_blocks, rest = divmod(self.config.n_steps, block)
        if not rest:
            return state
        # from the step after the blocks: where some flight has not stopped, state.k is that
        # step; where every flight has, the rest is not kept
        s_end, _ = self.steps(state, self.noise.steps(n_blocks * block, rest), rest)
        held = jax.tree_util.tree_map(
            lambda old, new: layout.select(stopped, old, new), state, s_end
        )
        return held._replace(k=jnp.where(jnp.all(stopped), state.k, s_end.k))


@jit(static_argnames=("ref_fn", "config"))
def rollout_jit(params: Params, key, ref_fn, config: SimConfig):
    """Jitted :func:`rollout`: compiles once per (reference function, config)."""
    return rollout(params, key, ref_fn, config)


def flight_metrics(sc, seed: int = 0) -> Metrics:
    """The metrics (numpy scalars) of one flight of scenario ``sc`` with gust seed ``seed``,
    recording nothing: what :func:`quadjax.simulate` reports, for the batch layer."""
    _, _, m = rollout_jit(as_arrays(sc.params), jax.random.key(seed), sc.ref_fn,
                          sc.config.replace(record_every=0))  # fmt: skip
    return jax.tree_util.tree_map(np.asarray, m)
