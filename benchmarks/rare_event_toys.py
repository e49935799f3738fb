"""Subset simulation on closed-form limit states in many dimensions: coverage of its 95 %
interval, bias and spread over repeats (the toys of tests/test_estimators.py).

    python benchmarks/rare_event_toys.py [--dim 10000] [--repeats 100] [--p 1e-3,1e-5,1e-7]

Saves benchmarks/results/rare_event_toys.json (rows of other toys, p or dimensions from
earlier runs stay) and prints one row per (toy, p): the
fraction of repeats whose interval covers p, the mean and spread of p_hat / p, the median
reported coefficient of variation and the evaluations spent.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_estimators import TOYS  # noqa: E402

import quadjax  # noqa: E402
from quadjax._base.files import write_json  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--p", default="1e-3,1e-5,1e-7")
    ap.add_argument("--toys", default=",".join(TOYS))
    ap.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "rare_event_toys.json")
    )
    a = ap.parse_args(argv)
    rows = []
    for toy in a.toys.split(","):
        for p in (float(x) for x in a.p.split(",")):
            levels = round(-math.log10(p)) + 2
            flights = 3000 * levels
            g = TOYS[toy](a.dim, p)
            t0 = time.perf_counter()
            rs = [quadjax.estimate_probability(g, a.dim, method="subset", flights=flights,
                                               levels=levels, seed=s) for s in range(a.repeats)]  # fmt: skip
            done = [r for r in rs if r.p is not None]
            ratio = np.array([r.p / p for r in done])
            row = {
                "toy": toy, "p": p, "dim": a.dim, "repeats": a.repeats, "estimated": len(done),
                "coverage": float(np.mean([r.ci_low <= p <= r.ci_high for r in done])),
                "mean_ratio": float(ratio.mean()), "sd_ratio": float(ratio.std(ddof=1)),
                "median_cov": float(np.median([r.cov for r in done])),
                "median_width": float(np.median([r.ci_high / r.ci_low for r in done])),
                "flights_mean": float(np.mean([r.flights for r in rs])), "budget": flights,
                "wall_s": time.perf_counter() - t0,
            }  # fmt: skip
            rows.append(row)
            print(f"{toy:>9} p {p:.0e}: covered {row['coverage']:.2f}, p_hat/p "
                  f"{row['mean_ratio']:.3f} +- {row['sd_ratio']:.3f} (cov {row['median_cov']:.3f}), "
                  f"width x{row['median_width']:.2f}, {row['flights_mean']:.0f} of {flights} "
                  f"evaluations, {len(done)}/{a.repeats} estimated, {row['wall_s']:.0f} s", flush=True)  # fmt: skip
    # rows of other (toy, p, dim) from earlier runs of the script stay
    old = json.loads(Path(a.out).read_text())["rows"] if Path(a.out).exists() else []
    key = lambda r: (r["toy"], r["p"], r["dim"])  # noqa: E731
    rows = [r for r in old if key(r) not in {key(x) for x in rows}] + rows
    write_json(Path(a.out), {"rows": rows, "machine": platform.machine(), "cpus": jax.device_count(),
                             "jax_version": jax.__version__, "dtype": str(np.dtype(jax.numpy.result_type(float)))})  # fmt: skip


if __name__ == "__main__":
    main()
