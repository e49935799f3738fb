r"""The closed loop as one pure step function and one ``lax.scan`` rollout.

One step at time :math:`t_k = k\,dt`:

1. reference :math:`(x_d, y_d, z_d, \psi_d)` and its rate (``jax.jvp``);
2. controller (position loops, Eq 18, command filter, attitude loops) on the observer's
   estimates -> commanded :math:`u`;
3. inverse mixing, rotor saturation, realised :math:`u`, rotor speeds, power;
4. gust (Dryden filter state) -> disturbance;
5. plant, observer (measurement :math:`y = x_1(t_k)`), battery and gust filter advance.

A rollout scans blocks of ``record_every`` steps, records one :class:`Sample` per block
(plus the final state), and accumulates :class:`Metrics` in the carry, so memory is
O(records), and O(1) when nothing is recorded. Each block is wrapped in
``jax.checkpoint`` when asked, so reverse-mode memory is O(blocks + block length).

A trajectory whose state turns non-finite, leaves ``divergence_bound`` or flips (roll or
pitch beyond ``max_tilt``) is frozen at the
start of the block in which that happened and flagged (:func:`guard`, checked once per block
of ``record_every`` steps, or 100 when nothing is recorded); its metrics stay finite.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import battery, controller, observer, plant, reference, wind
from quadjax.params import GustCoupling, Params, SimConfig


class SimState(NamedTuple):
    k: jax.Array  # () int32 step index
    plant: plant.PlantState
    observer: observer.ObserverState
    controller: controller.ControllerState
    wind: jax.Array  # (5,) Dryden filter state
    battery: battery.BatteryState
    acc: MetricsAcc
    diverged: jax.Array  # () bool


class MetricsAcc(NamedTuple):
    """Running sums for :class:`Metrics` (all () or small vectors)."""

    sq_err: jax.Array  # (4,) sum of squared errors (x, y, z, yaw) in the window
    sq_err_all: jax.Array  # (4,) the same over the whole flight
    n_all: jax.Array  # () steps accumulated (stops when a flight is frozen)
    max_abs_err: jax.Array  # (4,) max |error| (x, y, z, yaw) in the window
    max_pos_err: jax.Array  # () max Euclidean position error in the window [m]
    n_window: jax.Array  # () steps in the window
    max_att: jax.Array  # (2,) max |phi|, |theta| over the flight [rad]
    energy: jax.Array  # () integral of P over the flight [J]
    energy_window: jax.Array  # () integral of P over the window [J]
    effort: jax.Array  # () integral of sum_j (F_j - m g/4)^2 [N^2 s]
    tilt: jax.Array  # () integral of phi^2 + theta^2 [rad^2 s]
    force_range: jax.Array  # (2,) min and max rotor force over the flight [N]


class Metrics(NamedTuple):
    """Summary of one flight, computed in the graph. The window is t >= t_window."""

    rms: jax.Array  # (4,) rms error (x, y, z, yaw) in the window [m, m, m, rad] (see finalise)
    max_abs_err: jax.Array  # (4,) max |error| in the window
    max_pos_err: jax.Array  # () max Euclidean position error in the window [m]
    max_roll: jax.Array  # () max |phi| over the flight [rad]
    max_pitch: jax.Array  # () max |theta| over the flight [rad]
    energy: jax.Array  # () rotor energy over the flight [J]
    mean_power_window: jax.Array  # () mean rotor power in the window [W]
    tracking_cost: jax.Array  # () integral of |e_pos|^2 + e_yaw^2 over the window [m^2 s]
    effort: jax.Array  # () integral of sum_j (F_j - m g/4)^2 over the flight [N^2 s]
    tilt_cost: jax.Array  # () integral of phi^2 + theta^2 over the flight [rad^2 s]
    force_min: jax.Array  # () [N]
    force_max: jax.Array  # () [N]
    soc_final: jax.Array  # () [%]
    voltage_final: jax.Array  # () [V]
    battery_empty: jax.Array  # () bool
    endurance_min: jax.Array  # () minutes to cut-off at mean_power_window from a full pack
    diverged: jax.Array  # () bool


class Sample(NamedTuple):
    """One recorded instant (the arrays of a :class:`Trajectory` have a leading time axis)."""

    t: jax.Array  # () [s]
    pos: jax.Array  # (3,) true x, y, z [m]
    pos_ref: jax.Array  # (3,) desired x, y, z [m]
    att: jax.Array  # (3,) true phi, theta, psi [rad]
    att_ref: jax.Array  # (3,) phi_d, theta_d (Eq 18, unfiltered), psi_d [rad]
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


def t_window(config: SimConfig) -> float:
    """Start of the metrics window: ``t_transient``, but at most half the flight."""
    return min(config.t_transient, 0.5 * config.duration)


def derive_models(params: Params, config: SimConfig) -> Models:
    return Models(
        wind.discretise(params.wind, config.dt),
        battery.derive(params.battery, config.battery_extraction),
    )


def init_state(params: Params, models: Models, key, config: SimConfig) -> SimState:
    ic = params.init
    dtype = jnp.asarray(ic.x1).dtype
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    zero = jnp.zeros((), dtype)
    acc = MetricsAcc(
        jnp.zeros(4, dtype), jnp.zeros(4, dtype), zero, jnp.zeros(4, dtype), zero, zero, jnp.zeros(2, dtype), zero, zero,
        zero, zero, jnp.asarray([jnp.inf, -jnp.inf], dtype),
    )  # fmt: skip
    w0 = wind.init(models.wind, key) if config.wind else jnp.zeros(wind.N_STATES, dtype)
    return SimState(
        jnp.zeros((), jnp.int32),
        plant.PlantState(f(ic.x1), f(ic.x2)),
        observer.ObserverState(f(ic.x1hat), f(ic.x2hat)),
        controller.init(dtype),
        w0,
        battery.init(models.battery, params.battery),
        acc,
        jnp.zeros((), bool),
    )


def _zxy(v):
    """(x, y, z, ...) -> (z, x, y): world axes to the subsystem order of the position loops."""
    return jnp.stack([v[2], v[0], v[1]])


def _xyz(v6):
    """The (x, y, z) entries of a 6-vector in subsystem order (phi, theta, psi, z, x, y)."""
    return jnp.stack([v6[4], v6[5], v6[3]])


def step(state: SimState, params: Params, models: Models, key, ref_fn, config: SimConfig):
    """One closed-loop step: returns ``(next_state, sample at t_k)``."""
    dt = config.dt
    dtype = state.plant.x1.dtype
    t = state.k.astype(dtype) * dt
    t_ref = t if config.reference_period is None else jnp.mod(t, config.reference_period)
    ref, ref_dot = reference.evaluate(ref_fn, t_ref, params.reference)  # (x, y, z, psi)
    pos_d, pos_d_dot = _zxy(ref), _zxy(ref_dot)  # subsystem order z, x, y

    obs = state.observer
    u_cmd, ctrl_next, info = controller.step(
        state.controller, obs.x1hat, obs.x2hat, ref[3], ref_dot[3], pos_d, pos_d_dot,
        params.gains, params.nominal.g, dt, state.k == 0,
        config.ref_derivative, config.filter_wn, config.filter_zeta,
    )  # fmt: skip

    f_max = params.plant.f_max
    if config.voltage_sag:  # a tired pack loses thrust margin: F_max (V / V_full)^2, V <= V_full
        f_max = f_max * jnp.minimum(state.battery.voltage / models.battery.v_full, 1.0) ** 2
    forces = plant.saturate(
        plant.inverse_mixing(u_cmd), f_max, config.saturation, config.smooth_sharpness
    )
    u = plant.mixing(forces)
    speeds = plant.rotor_speeds(forces, params.plant.b)
    gyro = plant.gyro_speed(speeds)
    power = plant.rotor_power(speeds, params.plant.d)

    zeros3 = jnp.zeros(3, dtype)
    if config.wind:
        g_xyz = wind.gust(state.wind, models.wind)
        g_zxy = _zxy(g_xyz)
        wind_next = wind.step(state.wind, models.wind, key, state.k)
    else:
        g_xyz = g_zxy = zeros3
        wind_next = state.wind
    if GustCoupling(config.coupling) is GustCoupling.ACCELERATION:
        w_acc = jnp.concatenate([zeros3, params.wind.k_w * g_zxy])
        v_gust = jnp.zeros(6, dtype)
    else:
        w_acc = jnp.zeros(6, dtype)
        v_gust = jnp.concatenate([zeros3, g_zxy])

    plant_next = plant.step(
        state.plant, u, gyro, params.plant, dt, config.integrator, w_acc, v_gust
    )
    y = state.plant.x1
    g = params.gains
    obs_next = observer.step(
        obs, y, u, gyro, params.nominal, g.k1, g.k2, dt, info.u_xy, config.observer_xy
    )
    bat_next, current = battery.step(state.battery, power, models.battery, params.battery, dt)

    # metrics (position errors in x, y, z order)
    pos = _xyz(y)
    err = jnp.concatenate([pos - ref[:3], (y[2] - ref[3])[None]])
    in_window = t >= t_window(config) - 0.5 * dt
    a = state.acc
    w = in_window.astype(dtype)
    hover = params.plant.m * params.plant.g / 4
    pos_err = jnp.sqrt(jnp.sum(err[:3] ** 2))
    acc_next = MetricsAcc(
        a.sq_err + w * err**2,
        a.sq_err_all + err**2,
        a.n_all + 1.0,
        jnp.where(in_window, jnp.maximum(a.max_abs_err, jnp.abs(err)), a.max_abs_err),
        jnp.where(in_window, jnp.maximum(a.max_pos_err, pos_err), a.max_pos_err),
        a.n_window + w,
        jnp.maximum(a.max_att, jnp.abs(y[:2])),
        a.energy + power * dt,
        a.energy_window + w * power * dt,
        a.effort + jnp.sum((forces - hover) ** 2) * dt,
        a.tilt + (y[0] ** 2 + y[1] ** 2) * dt,
        jnp.stack(
            [
                jnp.minimum(a.force_range[0], forces.min()),
                jnp.maximum(a.force_range[1], forces.max()),
            ]
        ),
    )

    nxt = SimState(
        state.k + 1, plant_next, obs_next, ctrl_next, wind_next, bat_next, acc_next, state.diverged
    )

    sample = Sample(
        t, pos, ref[:3], y[:3], jnp.stack([info.phi_d, info.theta_d, ref[3]]),
        _xyz(obs.x1hat), obs.x1hat[:3], _xyz(state.plant.x2),
        forces, power, current, state.battery.voltage, battery.soc(models.battery, state.battery.it),
        g_xyz,
    )  # fmt: skip
    return nxt, sample


def guard(start: SimState, end: SimState, bound, max_tilt) -> SimState:
    """Divergence guard, applied once per block of steps (cheaper than per step).

    If ``end`` is non-finite, out of ``bound``, tilted past ``max_tilt`` in roll or pitch
    (the vehicle has flipped: Eq 18 never asks for more than 90 deg, and the loop does not
    recover), or the flight had already diverged, the
    trajectory is frozen at the block's start state and flagged; only the step counter
    moves on. So a diverged flight's metrics stay finite and it never touches the others.
    """
    diverged = start.diverged | ~_healthy(end, bound, max_tilt)
    frozen = jax.tree_util.tree_map(lambda new, old: jnp.where(diverged, old, new), end, start)
    return frozen._replace(k=end.k, diverged=diverged)


def _healthy(s: SimState, bound, max_tilt) -> jax.Array:
    vals = jnp.concatenate(
        [s.plant.x1, s.plant.x2, s.observer.x1hat, s.observer.x2hat, s.controller.epsilon_hat,
         s.controller.r, s.controller.r_dot, s.controller.theta_fuzzy.reshape(-1)]
    )  # fmt: skip
    upright = jnp.all(jnp.abs(s.plant.x1[:2]) < max_tilt)
    return jnp.all(jnp.isfinite(vals)) & jnp.all(jnp.abs(vals) < bound) & upright


def finalise(state: SimState, params: Params, models: Models, config: SimConfig) -> Metrics:
    """Metrics from the accumulated sums. ``endurance_min`` runs the battery model alone
    (:func:`quadjax.battery.endurance`) at the flight's mean power in the window: how long
    this vehicle would fly on a full pack at that power (NaN for a diverged flight)."""
    a = state.acc
    n = jnp.maximum(a.n_window, 1.0)
    # a flight frozen (diverged) before the window opened reports its rms over the steps it
    # flew instead of a meaningless 0
    n_all = jnp.maximum(a.n_all, 1.0)
    rms = jnp.where(a.n_window > 0, jnp.sqrt(a.sq_err / n), jnp.sqrt(a.sq_err_all / n_all))
    mean_power = a.energy_window / (n * config.dt)
    return Metrics(
        rms=rms,
        max_abs_err=a.max_abs_err,
        max_pos_err=a.max_pos_err,
        max_roll=a.max_att[0],
        max_pitch=a.max_att[1],
        energy=a.energy,
        mean_power_window=mean_power,
        tracking_cost=jnp.sum(a.sq_err) * config.dt,
        effort=a.effort,
        tilt_cost=a.tilt,
        force_min=a.force_range[0],
        force_max=a.force_range[1],
        soc_final=battery.soc(models.battery, state.battery.it),
        voltage_final=state.battery.voltage,
        battery_empty=state.battery.empty,
        endurance_min=battery.endurance(
            models.battery, params.battery, mean_power, valid=~state.diverged
        )
        / 60.0,
        diverged=state.diverged,
    )


def rollout(params: Params, key, ref_fn, config: SimConfig, remat: bool = False):
    """Run one flight. Returns ``(final_state, samples or None, metrics)``.

    ``samples`` has a leading axis of ``n_steps // record_every + 1`` (the last one is the
    final state) when ``config.record_every > 0``. Pure and traceable: jit, vmap and grad it.
    """
    models = derive_models(params, config)
    state = init_state(params, models, key, config)
    n = config.n_steps
    rec = config.record_every
    block = rec if rec > 0 else min(n, 100)
    n_blocks, rest = divmod(n, block)

    def one(s, _):
        s, sample = step(s, params, models, key, ref_fn, config)
        return s, sample

    def run_block(s):
        s_end, samples = jax.lax.scan(one, s, None, length=block)
        s_end = guard(s, s_end, config.divergence_bound, config.max_tilt)
        return s_end, (jax.tree_util.tree_map(lambda x: x[0], samples) if rec > 0 else None)

    if remat:
        run_block = jax.checkpoint(run_block)
    state, samples = jax.lax.scan(lambda s, _: run_block(s), state, None, length=n_blocks)
    if rest:
        s_end, _ = jax.lax.scan(one, state, None, length=rest)
        state = guard(state, s_end, config.divergence_bound, config.max_tilt)
    if rec > 0:
        _, last = step(state, params, models, key, ref_fn, config)
        samples = jax.tree_util.tree_map(
            lambda xs, x: jnp.concatenate([xs, x[None]]), samples, last
        )
    return state, samples, finalise(state, params, models, config)


@functools.partial(jax.jit, static_argnames=("ref_fn", "config"))
def rollout_jit(params: Params, key, ref_fn, config: SimConfig):
    """Jitted :func:`rollout`: compiles once per (reference function, config)."""
    return rollout(params, key, ref_fn, config)
