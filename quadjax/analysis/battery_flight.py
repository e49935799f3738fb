"""Flight time: fly a scenario's reference, repeated, until the pack reaches its cut-off.

It is the one rollout (:func:`quadjax.loop.closed_loop.rollout`) with a stop condition (the pack
empty or the flight diverged), checked after every block of 100 steps.
"""

from __future__ import annotations

import jax

from quadjax._base.compiling import jit
from quadjax._base.validation import check_range, check_seed
from quadjax.loop.closed_loop import rollout, rollout_jit
from quadjax.loop.scenarios import Scenario
from quadjax.params import as_arrays


def _stop(s):
    return s.battery.empty | s.diverged


@jit(static_argnames=("ref_fn", "config"))
def _fly_until_empty(params, key, ref_fn, config):
    final, _, m = rollout(params, key, ref_fn, config, stop=_stop)
    return final.k, final.battery.empty, final.diverged, m.energy_j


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
    seed = check_seed(seed)
    check_range("max_hours", max_hours, 0.0, 1000.0, lo_open=True, hi_open=False)
    params, key = as_arrays(sc.params), jax.random.key(seed)
    one_pass = sc.config.replace(record_every=0)
    cfg = one_pass.replace(
        reference_period=period or sc.config.duration, duration=max_hours * 3600.0
    )
    k, empty, diverged, energy = _fly_until_empty(params, key, sc.ref_fn, cfg)
    _, _, m = rollout_jit(params, key, sc.ref_fn, one_pass)
    drop = 100.0 - float(m.soc_final)
    return {
        "flight_time_s": float(k) * cfg.dt,
        "battery_reached_cutoff": bool(empty),
        "flight_diverged": bool(diverged),
        "flight_energy_j": float(energy),
        "flight_time_estimate_s": sc.config.duration * 100.0 / max(drop, 1e-9),
    }
