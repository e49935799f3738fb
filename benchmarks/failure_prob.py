"""Failure probabilities with intervals: the default estimator (auto: plain Monte Carlo or
subset simulation), plain Monte Carlo, FORM and importance sampling against a
20,000-flight truth, and every gain set at every realism level.

1. The tuned adam-mean gains at ``harsh`` (3x the cited sensor noise, 50 ms rotor lag),
   event ``diverged``, scenario 2, spread 0.4, 10 s flights: plain Monte Carlo with
   ``--truth`` flights (the truth, Wilson interval), then auto and mc at ``--flights``,
   FORM, and IS at ``--is-flights``.
2. The paper's gains and the adam-mean gains at ``off``, ``cited`` and ``harsh``: the
   default estimator at ``--flights``, and what it ran.

Writes results/failure_prob.json and prints a table. ``python benchmarks/failure_prob.py``
(about 15 min on 2 cores; ``--quick`` for a smoke run). The rare events against a brute
force of 10^6 flights are ``benchmarks/rare_events.py``.
"""

from __future__ import annotations

import argparse
import json
import math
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
    r = R.failure_probability(sc, R.FailureSpec(seed=HELD_OUT_SEED, **kw)).to_dict()
    for k in ("design_point", "trace", "worst"):  # arrays: not for the JSON
        r.pop(k, None)
    r["levels"] = [dict(lv) for lv in r["levels"]]
    for k, v in r.items():  # JSON has no inf (a diverged worst flight's margin)
        if isinstance(v, float) and not math.isfinite(v):
            r[k] = None
    r["label"] = label
    ci = f"[{r['ci_low']:.3g}, {r['ci_high']:.3g}]" if r["ci_high"] is not None else "(none)"
    extra = f", beta {r['beta']:.3f}" if r.get("beta") is not None else ""
    extra += f", ESS {r['ess']:.0f}" if r.get("ess") is not None else ""
    pt = "none" if r["p"] is None else f"{r['p']:.4g}"
    print(f"  {label:<28} {kw['event']:<9} {kw['method']:<4}->{r['method']:<6} p {pt} {ci} "
          f"{r['flights']} flights{extra} ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--truth", type=int, default=20000)
    ap.add_argument("--flights", type=int, default=10_000)
    ap.add_argument("--is-flights", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="1 s flights, small counts")
    ap.add_argument("--out", default=str(HERE / "failure_prob.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.truth, a.flights, a.is_flights = 1.0, 512, 256, 256
    report = json.loads((HERE / "tuning_report.json").read_text())
    adam = next(r for r in report["runs"] if r["label"] == "adam mean")["gains"]
    out = {"settings": {"scenario": 2, "inertia_spread": 0.4, "duration": a.duration,
                        "seed": HELD_OUT_SEED, "truth": a.truth, "flights": a.flights,
                        "is_flights": a.is_flights},
           "machine": {"processor": platform.processor() or platform.machine(),
                       "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
                       "quadjax": quadjax.__version__, "dtype": "float32"},
           "validation": [], "levels": []}  # fmt: skip
    print(f"scenario 2, spread 0.4, {a.duration:g} s flights, seed {HELD_OUT_SEED}")
    harsh = scenario_at(2, a.duration, "harsh", adam)
    out["validation"].append(_run("adam mean, harsh (truth)", harsh, event="diverged",
                                  method="mc", flights=a.truth))  # fmt: skip
    for method in ("auto", "mc", "form", "is"):
        n = a.is_flights if method in ("form", "is") else a.flights
        out["validation"].append(_run("adam mean, harsh", harsh, event="diverged",
                                      method=method, flights=n))  # fmt: skip
    for label, gains in (("paper", None), ("adam mean", adam)):
        for level in ("off", "cited", "harsh"):
            sc = scenario_at(2, a.duration, level, gains)
            out["levels"].append(_run(f"{label}, {level}", sc, event="diverged",
                                      method="auto", flights=a.flights))  # fmt: skip
    files.write_json(a.out, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
