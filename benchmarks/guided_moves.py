"""Gradient-guided moves against plain pCN inside subset simulation, at equal budgets,
timed: on the closed-form toys (where a gradient costs about one evaluation) and on real
flights (where it costs several).

    python benchmarks/guided_moves.py [--repeats 20] [--flight-repeats 3]

Writes results/guided_moves.json and prints, per case and move, the mean and spread of
p_hat / p (toys) or p_hat (flights), the acceptance, the evaluations and the wall time,
and the relative mean square error times the wall time (lower is better: the work a
given accuracy costs).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_estimators import TOYS  # noqa: E402

import quadjax  # noqa: E402
from quadjax._base import files  # noqa: E402
from quadjax.analysis import estimators  # noqa: E402
from quadjax.analysis import reliability as R  # noqa: E402

HERE = Path(__file__).parent / "results"


def _runs(g, dim, repeats, flights, levels, grad_g=None):
    t0 = time.perf_counter()
    rs = [quadjax.estimate_probability(g, dim, method="subset", flights=flights, levels=levels,
                                       seed=s, grad_g=grad_g) for s in range(repeats)]  # fmt: skip
    return rs, time.perf_counter() - t0


def _row(case, move, rs, wall, p_ref):
    done = [r for r in rs if r.p is not None]
    ratio = np.array([r.p / p_ref for r in done]) if done else np.array([np.nan])
    acc = [lv["acceptance"] for r in done for lv in r.levels if lv.get("acceptance") is not None]
    mse = float(np.mean((ratio - 1) ** 2))
    row = {"case": case, "move": move, "estimated": len(done), "repeats": len(rs),
           "mean_ratio": float(ratio.mean()), "sd_ratio": float(ratio.std(ddof=1)) if len(done) > 1 else None,
           "acceptance": float(np.mean(acc)) if acc else None,
           "flights": float(np.mean([r.flights for r in rs])), "wall_s": wall,
           "rel_mse_x_wall": mse * wall}  # fmt: skip
    print(f"{case:>28} {move:>6}: {len(done)}/{len(rs)} p/ref {row['mean_ratio']:.3f} "
          f"sd {row['sd_ratio'] or 0:.3f} acc {row['acceptance'] or 0:.2f} "
          f"{row['flights']:.0f} evaluations {wall:.1f} s, rel.mse x wall {row['rel_mse_x_wall']:.3g}",
          flush=True)  # fmt: skip
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--dim", type=int, default=1000)
    ap.add_argument("--flight-repeats", type=int, default=2)
    ap.add_argument("--out", default=str(HERE / "guided_moves.json"))
    a = ap.parse_args(argv)
    rows = []
    for toy in ("linear", "aggregate"):
        p = 1e-5
        g = TOYS[toy](a.dim, p)
        gg = jax.jit(lambda u, g=g: (g(u), jax.grad(lambda x: jnp.sum(g(x)))(u)))
        for move, grad in (("pcn", None), ("guided", gg)):
            rs, wall = _runs(g, a.dim, a.repeats, 15000, 7, grad)
            rows.append(_row(f"{toy}, {a.dim} dims, p 1e-5", move, rs, wall, p))
    # real flights: scenario 2, 10 s flights, the paper's gains, tilt above 35.82 deg, whose
    # p is 1.0e-3 in the brute force of benchmarks/rare_events.py (10^6 flights)
    sc = quadjax.build(2, duration=10.0)
    spec = R.FailureSpec(event="tilt:35.82", flights=6000)
    nc = estimators.level_size(spec.flights, spec.p0, spec.levels) // 10
    g, dim, _, grad_g = R.flight_limit_state(sc, spec, max(2, nc - nc % 2))
    results = {}
    for move, grad in (("pcn", None), ("guided", grad_g)):
        results[move] = _runs(g, dim, a.flight_repeats, spec.flights, spec.levels, grad)
    for move, (rs, wall) in results.items():
        rows.append(_row("flights, 10 s, tilt:35.82 (p 1.0e-3)", move, rs, wall, 1.0e-3))
    files.write_json(Path(a.out), {"rows": rows, "machine": platform.machine(),
                                   "devices": jax.device_count(), "jax_version": jax.__version__})  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
