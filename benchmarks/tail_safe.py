"""Tail-safe tuning: trained at ``cited``, judged at ``harsh``.

At the issue's budget (scenario 2, 30 steps x 16 flights x 10 s, seed 0, trained with the
cited sensor noise and 25 ms rotor lag), three tuners:

- ``adam-mean``: the default loss and validation;
- ``adam-cvar``: CVaR 0.2 of the flights' costs;
- ``adversarial``: ``quadjax tune --adversarial`` (hardened flights in every batch and the
  3,000-flight tail screen on returned points).

Each tuned set and the paper's gains then fly the same held-out flights at ``harsh`` (3x
the cited sensor noise, 50 ms rotor lag; seed 4242, 60 s, inertia spread 0.4): the mean
position rms, the diverged count, and each tuner's price in flights simulated and wall
time. ``python benchmarks/tail_safe.py [--judge 2000] [--only adversarial]``; writes
results/tail_safe/summary.json (about 30 min on 2 cores at the defaults).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

import quadjax
from quadjax._base import files
from quadjax.analysis import tuning
from quadjax.analysis.sampling import HELD_OUT_SEED
from quadjax.analysis.tuning_report import held_out
from quadjax.loop.scenarios import scenario_at

HERE = Path(__file__).parent / "results" / "tail_safe"

TUNERS = {
    "adam-mean": {},
    "adam-cvar": {"cvar": 0.2},
    "adversarial": {"adversary": tuning.Adversary(), "tail_count": tuning.TAIL_COUNT},
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--judge", type=int, default=2000, help="held-out 60 s flights at harsh")
    ap.add_argument("--only", default=",".join(TUNERS), help="comma-separated tuners")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--out", default=str(HERE / "summary.json"))
    a = ap.parse_args(argv)
    train = scenario_at(2, 10.0, "cited")
    judge = scenario_at(2, 60.0, "harsh")
    out = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                       "jax": jax.__version__, "dtype": str(jax.numpy.result_type(float))},
           "settings": {"steps": a.steps, "batch": a.batch, "duration": 10.0, "trained_at": "cited",
                        "judged_at": "harsh", "judge_flights": a.judge, "judge_seed": HELD_OUT_SEED,
                        "judge_duration": 60.0},
           "rows": []}  # fmt: skip
    path = Path(a.out)
    kept = []  # rows of the tuners not rerun, kept from an earlier run of the same settings
    if path.exists() and set(a.only.split(",")) != set(TUNERS):
        old = json.loads(path.read_text())
        if old.get("settings") == out["settings"]:
            kept = [r for r in old["rows"] if r["gains"] not in a.only.split(",") + ["paper"]]
    paper = held_out(judge, judge.params.gains, a.judge)
    out["rows"].append({"gains": "paper", "mean": paper["mean"], "diverged": paper["diverged"],
                        "worst_decile": paper["worst_decile"]})  # fmt: skip
    out["rows"] += kept
    print(f"paper at harsh: mean {paper['mean']:.4f} m, {paper['diverged']} of {a.judge} lost")
    for name in a.only.split(","):
        t0 = time.perf_counter()
        res = quadjax.tune(train, tuning.TuneSpec(a.steps, a.batch, **TUNERS[name]), progress=True)
        wall = time.perf_counter() - t0
        h = held_out(judge, res.gains, a.judge)
        row = {"gains": name, "mean": h["mean"], "diverged": h["diverged"],
               "worst_decile": h["worst_decile"], "cut_vs_paper": 1 - h["mean"] / paper["mean"],
               "train_flights": res.flights, "val_flights": res.val_flights, "tune_wall_s": wall,
               "best_step": res.best_step,
               "gains_values": {k: np.asarray(v).tolist() for k, v in res.gains._asdict().items()}}  # fmt: skip
        out["rows"].append(row)
        print(f"{name}: mean {h['mean']:.4f} m ({100 * row['cut_vs_paper']:.0f} % below the "
              f"paper's), {h['diverged']} of {a.judge} lost; tuned in {wall:.0f} s, "
              f"{res.flights} training flights, best step {res.best_step}")  # fmt: skip
        files.write_json(path, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
