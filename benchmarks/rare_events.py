"""Failure probabilities of real flights against brute force: 10^6 plain Monte-Carlo
flights once, then the default estimator (``auto``) at events of p near 1e-2, 1e-3 and
1e-4, repeated over seeds, and importance sampling around the design point beside it.

Scenario 2, the paper's gains, realism off, inertia spread 0.4, 10 s flights; the events
are max tilt above the brute force's quantiles at those p. The brute force is a sweep with
the held-out seed into ``runs/brute_force`` (resumable: run again to continue it); the
estimators draw their own standard normals, independent of it.

    python benchmarks/rare_events.py [--brute 1000000] [--flights 10000] [--repeats 4]

Writes results/rare_events.json and prints one row per (event, estimator, seed).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import quadjax  # noqa: E402
from quadjax._base import files  # noqa: E402
from quadjax.analysis import reliability as R  # noqa: E402
from quadjax.analysis.estimators import wilson  # noqa: E402
from quadjax.analysis.sampling import HELD_OUT_SEED  # noqa: E402

HERE = Path(__file__).parent / "results"
ROOT = Path(__file__).resolve().parents[1]


def brute_force(sc, count: int, folder: Path) -> np.ndarray:
    """Every flight's max tilt (deg; +inf where it diverged) of ``count`` sweep flights."""
    t0 = time.perf_counter()
    r = quadjax.run_sweep(sc, quadjax.SweepSpec(count, 0.4, base_seed=HELD_OUT_SEED),
                          out=folder, resume=folder.exists(), progress=True)  # fmt: skip
    m = r.metrics
    tilt = np.asarray(m.max_tilt, np.float64)
    tilt = np.where(np.asarray(m.diverged) | np.isnan(tilt), np.inf, tilt)
    print(f"brute force: {count} flights in {time.perf_counter() - t0:.0f} s", flush=True)
    return tilt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--brute", type=int, default=1_000_000)
    ap.add_argument("--flights", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--p", default="1e-2,1e-3,1e-4")
    ap.add_argument("--is-flights", type=int, default=2000, help="0: no importance sampling")
    ap.add_argument("--out", default=str(HERE / "rare_events.json"))
    a = ap.parse_args(argv)
    sc = quadjax.build(2, duration=10.0)
    tilt = brute_force(sc, a.brute, ROOT / "runs" / f"brute_force_{a.brute}")
    rows = []
    for p in (float(x) for x in a.p.split(",")):
        threshold = round(float(np.quantile(tilt, 1 - p)), 2)
        k = int(np.sum(tilt > threshold))
        lo, hi = wilson(k, a.brute)
        truth = {"event": f"tilt:{threshold:g}", "p": k / a.brute, "ci_low": lo, "ci_high": hi,
                 "failures": k, "flights": a.brute}  # fmt: skip
        print(f"tilt > {threshold:g} deg: truth {k / a.brute:.3g} [{lo:.3g}, {hi:.3g}] ({k})")
        runs = [("auto", a.flights, s) for s in range(a.repeats)]
        runs += [("is", a.is_flights, 0)] if a.is_flights else []
        for method, flights, seed in runs:
            spec = R.FailureSpec(event=truth["event"], method=method, flights=flights, seed=seed)
            r = R.failure_probability(sc, spec)
            row = {k2: r.get(k2) for k2 in ("p", "ci_low", "ci_high", "flights", "method",
                                             "reason", "cov", "wall_s", "ess", "beta")}  # fmt: skip
            row.update(requested=method, seed=seed, truth=truth)
            row["ratio"] = None if r["p"] in (None, 0) else r["p"] / truth["p"]
            row["meets_truth"] = (r["ci_low"] is not None and r["ci_high"] is not None
                                  and r["ci_low"] <= hi and lo <= r["ci_high"])  # fmt: skip
            rows.append(row)
            ci = (
                "no interval"
                if r["ci_high"] is None
                else f"[{r['ci_low']:.3g}, {r['ci_high']:.3g}]"
            )
            pt = "none" if r["p"] is None else f"{r['p']:.3g}"
            print(f"  {method:>4} seed {seed}: {r['method']} p {pt} {ci}, {r['flights']} flights, "
                  f"{r['wall_s']:.0f} s; meets the truth: {row['meets_truth']}", flush=True)  # fmt: skip
    files.write_json(Path(a.out), {
        "rows": rows, "brute_force": a.brute, "scenario": 2, "duration": 10.0,
        "inertia_spread": 0.4, "gains": "paper", "realism": "off",
        "machine": platform.machine(), "devices": jax.device_count(),
        "jax_version": jax.__version__, "dtype": str(np.dtype(jax.numpy.result_type(float))),
    })  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
