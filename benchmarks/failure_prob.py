"""Failure probabilities with intervals: plain Monte Carlo, FORM and importance sampling
against a 20,000-flight truth, and every gain set at every realism level.

1. The tuned adam-mean gains at ``harsh`` (3x the cited sensor noise, 50 ms rotor lag),
   event ``diverged``, scenario 2, spread 0.4, 10 s flights: plain Monte Carlo with
   ``--truth`` flights (the truth, Wilson interval), then MC, FORM and IS at ``--flights``.
2. The paper's gains and the adam-mean gains at ``off``, ``cited`` and ``harsh``: the IS
   estimate and interval at ``--flights`` (plus FORM's search), and its flights.
3. A rare event: max tilt above ``--tilt`` degrees for the paper's gains at ``off``, each
   estimator at the same budget.

Writes results/failure_prob.json and prints a table. ``python benchmarks/failure_prob.py``
(about 20 min on 2 cores; ``--quick`` for a smoke run).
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

import quadjax  # noqa: E402
from quadjax._base import files  # noqa: E402
from quadjax.analysis import reliability as R  # noqa: E402
from quadjax.analysis.sampling import HELD_OUT_SEED  # noqa: E402
from quadjax.loop.scenarios import scenario_at  # noqa: E402

HERE = Path(__file__).parent / "results"


def _run(label, sc, **kw):
    t0 = time.perf_counter()
    r = R.failure_probability(sc, R.FailureSpec(seed=HELD_OUT_SEED, **kw))
    r.pop("design_point", None)
    r.pop("trace", None)  # every flight's flag and weight: not for the JSON
    r["label"] = label
    ci = f"[{r['ci_low']:.3g}, {r['ci_high']:.3g}]" if r["ci_low"] is not None else "(none)"
    extra = f", beta {r['beta']:.3f}" if "beta" in r else ""
    extra += f", ESS {r['ess']:.0f}" if "ess" in r else ""
    print(f"  {label:<28} {kw['event']:<9} {kw['method']:<4} p {r['p']:.4g} {ci} "
          f"{r['flights']} flights{extra} ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--truth", type=int, default=20000)
    ap.add_argument("--flights", type=int, default=2000)
    ap.add_argument("--tilt", type=float, default=38.0)
    ap.add_argument("--quick", action="store_true", help="1 s flights, small counts")
    ap.add_argument("--out", default=str(HERE / "failure_prob.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.truth, a.flights = 1.0, 512, 256
    report = json.loads((HERE / "tuning_report.json").read_text())
    adam = next(r for r in report["runs"] if r["label"] == "adam mean")["gains"]
    out = {"settings": {"scenario": 2, "inertia_spread": 0.4, "duration": a.duration,
                        "seed": HELD_OUT_SEED, "truth": a.truth, "flights": a.flights},
           "machine": {"processor": platform.processor() or platform.machine(),
                       "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
                       "quadjax": quadjax.__version__, "dtype": "float32"},
           "validation": [], "levels": [], "rare": []}  # fmt: skip
    print(f"scenario 2, spread 0.4, {a.duration:g} s flights, seed {HELD_OUT_SEED}")
    harsh = scenario_at(2, a.duration, "harsh", adam)
    out["validation"].append(_run("adam mean, harsh (truth)", harsh, event="diverged",
                                  method="mc", flights=a.truth))  # fmt: skip
    for method in ("mc", "form", "is"):
        out["validation"].append(_run("adam mean, harsh", harsh, event="diverged",
                                      method=method, flights=a.flights))  # fmt: skip
    for label, gains in (("paper", None), ("adam mean", adam)):
        for level in ("off", "cited", "harsh"):
            sc = scenario_at(2, a.duration, level, gains)
            out["levels"].append(_run(f"{label}, {level}", sc, event="diverged", method="is",
                                      flights=a.flights))  # fmt: skip
    paper = scenario_at(2, a.duration, "off", None)
    for method in ("mc", "form", "is"):
        out["rare"].append(_run("paper, off", paper, event=f"tilt:{a.tilt:g}", method=method,
                                flights=a.flights))  # fmt: skip
    files.write_json(a.out, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
