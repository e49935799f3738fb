"""Flight time: fly a scenario's reference, repeated, until the pack reaches its cut-off."""

from __future__ import annotations

import functools

import jax

from quadjax.params import as_arrays
from quadjax.scenarios import Scenario
from quadjax.simulate import derive_models, guard, init_state, step

_BLOCK = 1000  # steps between checks of the battery flag


@functools.partial(jax.jit, static_argnames=("ref_fn", "config", "max_steps"))
def _fly_until_empty(params, key, ref_fn, config, max_steps):
    models = derive_models(params, config)
    state = init_state(params, models, key, config)

    def block(s):
        s_end, _ = jax.lax.scan(
            lambda c, _: (step(c, params, models, key, ref_fn, config)[0], None),
            s, None, length=_BLOCK,
        )  # fmt: skip
        return guard(s, s_end, config.divergence_bound, config.max_tilt)

    def cond(s):
        return ~s.battery.empty & ~s.diverged & (s.k < max_steps)

    final = jax.lax.while_loop(cond, block, state)
    return final.k, final.battery.empty, final.diverged, final.acc.energy


def flight_time(
    sc: Scenario, seed: int = 0, max_hours: float = 6.0, period: float | None = None
) -> dict:
    """Simulated flight time to cut-off, and the paper's kind of estimate.

    The reference repeats with ``period`` (default: the scenario's duration; the circle of
    scenarios 1-2 closes after 60 s). The estimate extrapolates the SOC drop of one pass
    linearly: ``t_est = duration * 100 / (100 - SOC_end)``, which ignores the steeper end of the
    discharge curve. Returns seconds; ``battery_reached_cutoff`` is False when ``max_hours``
    ran out first.
    """
    from quadjax.api import simulate

    cfg = sc.config.replace(reference_period=period or sc.config.duration, record_every=0)
    max_steps = int(max_hours * 3600 / cfg.dt)
    k, empty, diverged, energy = _fly_until_empty(
        as_arrays(sc.params), jax.random.key(seed), sc.ref_fn, cfg, max_steps
    )
    one = simulate(sc, seed=seed, record_every=0)
    drop = 100.0 - float(one.metrics.soc_final)
    return {
        "flight_time_s": float(k) * cfg.dt,
        "battery_reached_cutoff": bool(empty),
        "flight_diverged": bool(diverged),
        "flight_energy_j": float(energy),
        "flight_time_estimate_s": sc.config.duration * 100.0 / max(drop, 1e-9),
    }
