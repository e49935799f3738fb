"""How robust is it? Worst cases by gradient against random sampling, on scenario 2
(inertia spread 0.4, 10 s flights), for the paper's gains and tuned sets.

- The paper's gains at ``off``: the worst max tilt found inside the box and the gust ball
  at beta = 3, 4 and 4.75, against the worst of random sweeps of 1x and 4x the search's
  budget (and of 1000 and 4000 random flights, with their wall time).
- The same search for the distance to divergence (``divergence``): does any failure exist
  inside the box and the ball, and how hard did the search push?
- The tuned set (``benchmarks/results/tuned/afbc``, the tuning report's adam-mean gains:
  the same numbers) at beta = 4.75.
- The adam-mean gains at ``harsh`` (3x the cited sensor noise, 50 ms rotor lag), where
  about 2 % of random flights fail: the search for ``divergence`` at beta = 3, and the
  flights it needs to find its first failure against random sampling's first failure.

Writes results/robustness.json and prints a table. ``python benchmarks/robustness.py``
(about 15 min on 2 cores; ``--quick`` for a smoke run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import quadjax  # noqa: E402
from quadjax._base import files
from quadjax.analysis import falsification as W  # noqa: E402
from quadjax.analysis import sweep  # noqa: E402
from quadjax.analysis.sampling import HELD_OUT_SEED  # noqa: E402
from quadjax.app import api, inputs
from quadjax.loop import checks
from quadjax.loop.scenarios import scenario_at  # noqa: E402

HERE = Path(__file__).parent / "results"


def _first_failure(sc, count, seed) -> dict:
    """Random sampling's first diverged flight (1-based), in a sweep of ``count``."""
    r = sweep.run_sweep(sc, sweep.SweepSpec(count, 0.4, base_seed=seed))
    div = np.flatnonzero(r.diverged)
    return {"flights": count, "diverged": int(len(div)),
            "first_failure_at": int(div[0]) + 1 if len(div) else None,
            "wall_s": r.summary["performance"]["wall_s"]}  # fmt: skip


def _search(label, sc, spec, multiples=(1, 4)):
    t0 = time.perf_counter()
    found = api.worst_case(sc, spec)
    first = next((h["flights"] for h in found.history if h["diverged_found"]), None)
    row = {"label": label, "margin_name": spec.margin, "beta": spec.beta,
           "margin": found.margin,
           "diverged": found.diverged, "flights": found.flights, "wall_s": found.wall_s,
           "compile_s": found.compile_s, "norm": found.norm,
           "factors": np.asarray(found.disturbance.factors).tolist(),
           "first_failure_at": first, "explore_worst": found.explore_worst,
           "history": [h["best_margin"] for h in found.history], "random": []}  # fmt: skip
    for m in multiples:
        b = W.random_worst(sc, spec, m * spec.budget, HELD_OUT_SEED)
        row["random"].append({**b, "multiple": m})
    rnd = ", ".join(f"random x{b['multiple']}: {b['worst']:.4g} ({b['diverged']} diverged)"
                    for b in row["random"])  # fmt: skip
    print(f"  {label:<34} beta {spec.beta:<4g} {spec.margin:<11} search {found.margin:.4g}"
          f"{' DIVERGED' if found.diverged else ''} in {found.flights} flights "
          f"({found.wall_s:.0f} s); {rnd}  [{time.perf_counter() - t0:.0f} s]", flush=True)  # fmt: skip
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--budget", type=int, default=640)
    ap.add_argument("--starts", type=int, default=16)
    ap.add_argument("--quick", action="store_true", help="1 s flights, a tiny budget")
    ap.add_argument("--out", default=str(HERE / "robustness.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.budget, a.starts = 1.0, 48, 8
    report = json.loads((HERE / "tuning_report.json").read_text())
    adam_mean = next(r for r in report["runs"] if r["label"] == "adam mean")["gains"]
    tuned = checks.gains_to_dict(inputs.load_gains(HERE / "tuned" / "afbc" / "gains.json"))
    assert all(np.allclose(tuned[k], adam_mean[k]) for k in adam_mean)  # one set, two homes
    spec = lambda **kw: W.WorstCaseSpec(budget=a.budget, starts=a.starts, seed=1, **kw)  # noqa: E731
    out = {"settings": {"scenario": 2, "inertia_spread": 0.4, "duration": a.duration,
                        "budget": a.budget, "starts": a.starts, "random_seed": HELD_OUT_SEED},
           "machine": {"processor": platform.processor() or platform.machine(),
                       "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
                       "quadjax": quadjax.__version__, "dtype": "float32",
                       "python": sys.version.split()[0]},
           "searches": [], "random_reference": {}}  # fmt: skip
    paper_off = scenario_at(2, a.duration, "off", None)
    print(f"scenario 2, spread 0.4, {a.duration:g} s flights, budget {a.budget} flights "
          f"({a.starts} starts), random flights from seed {HELD_OUT_SEED}")  # fmt: skip
    for n in (1000, 4000):
        out["random_reference"][str(n)] = W.random_worst(paper_off, spec(), n, HELD_OUT_SEED)
        r = out["random_reference"][str(n)]
        print(f"  paper gains, off: worst max tilt of {n} random flights {r['worst']:.4g} deg "
              f"({r['wall_s']:.1f} s)", flush=True)  # fmt: skip
    for beta in (3.0, 4.0, 4.75):
        out["searches"].append(_search("paper, off", paper_off, spec(beta=beta)))
    out["searches"].append(_search("paper, off", paper_off, spec(beta=4.75, margin="divergence")))
    tuned_off = scenario_at(2, a.duration, "off", adam_mean)
    out["searches"].append(_search("adam mean (tuned/afbc), off", tuned_off, spec(beta=4.75)))
    out["searches"].append(_search("adam mean (tuned/afbc), off", tuned_off,
                                   spec(beta=4.75, margin="divergence")))  # fmt: skip
    harsh = scenario_at(2, a.duration, "harsh", adam_mean)
    out["searches"].append(_search("adam mean, harsh", harsh, spec(beta=3.0, margin="divergence")))
    out["harsh_random_first_failure"] = _first_failure(harsh, 1000, HELD_OUT_SEED)
    print(f"  adam mean, harsh: random sampling's first failure at flight "
          f"{out['harsh_random_first_failure']['first_failure_at']} "
          f"({out['harsh_random_first_failure']['diverged']} of 1000 diverged)")  # fmt: skip
    files.write_json(a.out, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
