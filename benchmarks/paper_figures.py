"""The numbers behind the README's side-by-side with the paper's Figs 5-18.

Flies scenarios 1, 2 (seed 0) and 3 with the default (paper) observer form, and prints and
saves what each of the paper's figures shows: position ranges and errors after the
transient, roll / pitch / yaw ranges, rotor-force range, current, voltage and SOC, and the
gust amplitude. ``python benchmarks/paper_figures.py`` writes
``benchmarks/results/paper_figures.json``.
"""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

import jax
import numpy as np

import quadjax


def describe(flight) -> dict:
    s = flight.arrays()
    t = s["t"]
    late = t >= 10.0
    att = np.degrees(s["att"])
    err = np.abs(s["pos"] - s["pos_ref"])
    rng = lambda a: [round(float(a.min()), 3), round(float(a.max()), 3)]  # noqa: E731
    return {
        "x_range_m": rng(s["pos"][:, 0]),
        "y_range_m": rng(s["pos"][:, 1]),
        "z_range_m": rng(s["pos"][:, 2]),
        "max_err_after_10s_cm": [round(100 * float(v), 2) for v in err[late].max(axis=0)],
        "roll_range_deg": rng(att[:, 0]),
        "pitch_range_deg": rng(att[:, 1]),
        "yaw_range_deg": rng(att[:, 2]),
        "force_range_n": rng(s["forces"]),
        "current_range_a": rng(s["current"]),
        "voltage_start_end_v": [
            round(float(s["voltage"][0]), 3),
            round(float(s["voltage"][-1]), 3),
        ],
        "soc_end_pct": round(float(s["soc"][-1]), 3),
        "gust_std_mps": [round(float(v), 3) for v in s["gust"].std(axis=0)],
        "gust_max_abs_mps": [round(float(v), 3) for v in np.abs(s["gust"]).max(axis=0)],
        "energy_j": round(float(flight.metrics.energy_j), 1),
        "diverged": bool(flight.metrics.diverged),
    }


def main(out="benchmarks/results/paper_figures.json"):
    res = {
        "machine": platform.processor() or platform.machine(),
        "jax_version": jax.__version__,
        "dtype": str(jax.numpy.result_type(float)),
    }
    for number in (1, 2, 3):
        for form in ("virtual", "thrust"):
            f = quadjax.simulate(number, seed=0, observer_xy=form)
            res[f"scenario{number}_{form}"] = describe(f)
            print(f"scenario {number}, observer_xy={form}: {res[f'scenario{number}_{form}']}")
    # Fig. 10's gusts look about 0.15 of the model's sigma: the gust-scale parameter
    p2 = quadjax.get_scenario(2).params
    scaled = p2._replace(wind=p2.wind._replace(scale=0.15))
    res["scenario2_gust_scale_0.15"] = describe(quadjax.simulate(2, seed=0, params=scaled))
    print(f"scenario 2, gust scale 0.15: {res['scenario2_gust_scale_0.15']}")
    Path(out).write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
