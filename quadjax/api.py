"""The Python API that notebooks and the CLI use: simulate a scenario, get a flight back."""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from quadjax.params import Gains, Params, as_arrays
from quadjax.scenarios import Scenario, get_scenario
from quadjax.simulate import Metrics, Sample, rollout_jit
from quadjax.validation import check_config, check_params

RECORD_DT = 0.01  # default recording interval [s]


def _finite_or_none(x):
    x = float(x)
    return x if np.isfinite(x) else None


class Flight(NamedTuple):
    """One simulated flight: the recorded trajectory, its metrics and what produced it."""

    samples: Sample  # numpy arrays with a leading time axis
    metrics: Metrics  # numpy scalars / small arrays
    scenario: Scenario
    seed: int

    def arrays(self) -> dict:
        """The trajectory as a flat dict of arrays (the keys of ``trajectory.npz``)."""
        return {k: np.asarray(v) for k, v in self.samples._asdict().items()}

    def summary(self) -> dict:
        """Plain-float summary of the metrics (errors after the transient, energy, battery)."""
        m = self.metrics
        rms, mx = np.asarray(m.rms), np.asarray(m.max_abs_err)
        return {
            "rms_x_m": float(rms[0]), "rms_y_m": float(rms[1]), "rms_z_m": float(rms[2]),
            "rms_yaw_rad": float(rms[3]),
            "max_err_x_m": float(mx[0]), "max_err_y_m": float(mx[1]), "max_err_z_m": float(mx[2]),
            "max_err_yaw_rad": float(mx[3]), "max_pos_err_m": float(m.max_pos_err),
            "max_roll_deg": float(np.degrees(m.max_roll)),
            "max_pitch_deg": float(np.degrees(m.max_pitch)),
            "energy_j": float(m.energy), "mean_power_window_w": float(m.mean_power_window),
            "force_min_n": float(m.force_min), "force_max_n": float(m.force_max),
            "soc_final_pct": float(m.soc_final), "voltage_final_v": float(m.voltage_final),
            "battery_empty": bool(m.battery_empty), "endurance_min": _finite_or_none(m.endurance_min),
            "diverged": bool(m.diverged),
        }  # fmt: skip


def build(
    scenario: int | Scenario = 1,
    *,
    duration: float | None = None,
    dt: float | None = None,
    gains: Gains | None = None,
    params: Params | None = None,
    record_every: int | None = None,
    **config_changes,
) -> Scenario:
    """A validated scenario with the given overrides (nothing is compiled here)."""
    sc = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
    changes = dict(config_changes)
    if duration is not None:
        changes["duration"] = float(duration)
    if dt is not None:
        changes["dt"] = float(dt)
    cfg = check_config(sc.config.replace(**changes) if changes else sc.config)
    if record_every is None and "record_every" not in changes:
        record_every = max(1, int(round(RECORD_DT / cfg.dt)))
    if record_every is not None:
        cfg = cfg.replace(record_every=int(record_every))
    p = sc.params if params is None else params
    if gains is not None:
        p = p._replace(gains=gains)
    check_params(p, cfg)
    return sc.replace(params=p, config=cfg)


def simulate(scenario: int | Scenario = 1, *, seed: int = 0, **overrides) -> Flight:
    """Simulate one flight of ``scenario`` (1, 2, 3 or a :class:`Scenario`).

    Keyword overrides: ``duration``, ``dt``, ``gains``, ``params``, ``record_every`` and any
    :class:`~quadjax.params.SimConfig` field. ``seed`` picks the gust (scenario 2). Changing
    gains, initial conditions, reference parameters or the seed never recompiles.
    """
    from quadjax.validation import check_seed

    seed = check_seed(seed)
    sc = build(scenario, **overrides)
    _, samples, metrics = rollout_jit(
        as_arrays(sc.params), jax.random.key(seed), sc.ref_fn, sc.config
    )
    to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)  # noqa: E731
    return Flight(to_np(samples), to_np(metrics), sc, seed)
