"""A sweep's peak memory against its flight count, with its table held and not held.

``quadjax sweep --scenario 2 --seeds N --inertia-spread 0.4 --duration 1`` in a fresh
process, once with the table held (``sweep.HOLD_MAX_FLIGHTS`` set above N) and once not
(set below N: the rows read back from the segment files, ``run_sweep(hold=False)``), each
after a warm-up run of the same command on one compilation cache. Per run: the wall time,
the peak resident memory (``ru_maxrss`` of the command's process alone) and whether the two
runs wrote the same table.npz and summary statistics (their counts, maxima and
percentiles equal, their means and standard deviations to 1e-12).

    python benchmarks/sweep_memory.py                        # 2 x 10^5 and 10^6 flights
    python benchmarks/sweep_memory.py --sizes 200000 3000000

About 7 minutes on 2 cores at the default sizes. Writes
``benchmarks/results/sweep_memory.json`` (docs/performance.md#segments).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys
from pathlib import Path

from throughput import _fresh_user, _peak_run

HERE = Path(__file__).parent
RESULTS = HERE / "results"

#: The sweep command with HOLD_MAX_FLIGHTS set from argv[1].
_CHILD = ("import sys; from quadjax.analysis import sweep; sweep.HOLD_MAX_FLIGHTS = "
          "int(sys.argv[1]); from quadjax.app.cli import main; sys.exit(main(sys.argv[2:]))")  # fmt: skip


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _same_summary(a: dict, b: dict) -> bool:
    """Counts, maxima and percentiles equal; means and standard deviations to 1e-12."""
    for name, m in a.items():
        n = b[name]
        if not isinstance(m, dict) or "mean" not in m:
            if m != n:
                return False
            continue
        for k, v in m.items():
            close = abs(n[k] - v) <= 1e-12 * abs(v) if k in ("mean", "std") else n[k] == v
            if not close:
                return False
    return True


def _run(seeds: int, hold: bool, tmp: Path, env: dict) -> dict:
    limit = seeds if hold else seeds - 1
    out = tmp / f"{'held' if hold else 'streamed'}-{seeds}"
    cmd = [sys.executable, "-c", _CHILD, str(limit), "sweep", "--scenario", "2", "--seeds",
           str(seeds), "--inertia-spread", "0.4", "--duration", "1", "--out", str(out)]  # fmt: skip
    wall, peak = _peak_run(cmd, env)
    summary = json.loads((out / "summary.json").read_text())
    return {"seeds": seeds, "held": hold, "wall_s": wall, "peak_rss_bytes": peak,
            "steady_traj_steps_per_s": summary["performance"]["traj_steps_per_s"],
            "table_sha256": _digest(out / "table.npz"), "metrics": summary["metrics"]}  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[200_000, 1_000_000])
    args = ap.parse_args()
    import jax

    tmp, env = _fresh_user()
    _run(min(args.sizes), True, tmp / "warm-up", env)  # fills the compilation cache
    rows = []
    for seeds in args.sizes:
        held, streamed = _run(seeds, True, tmp, env), _run(seeds, False, tmp, env)
        same = (held["table_sha256"] == streamed["table_sha256"]
                and _same_summary(held["metrics"], streamed["metrics"]))  # fmt: skip
        for r in (held, streamed):
            r.pop("metrics")
            r["same_as_held"] = same
            rows.append(r)
            print(f"  {seeds:>9} flights, {'held' if r['held'] else 'not held'}: "
                  f"{r['peak_rss_bytes'] / 2**20:.0f} MiB peak, {r['wall_s']:.1f} s wall"
                  f"{'' if r['held'] else ', the same table.npz and statistics: ' + str(same)}",
                  flush=True)  # fmt: skip
    result = {"machine": platform.machine(), "processor": platform.processor(),
              "jax_version": jax.__version__, "dtype": "float32", "rows": rows,
              "command": "quadjax sweep --scenario 2 --seeds N --inertia-spread 0.4 --duration 1"}  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / "sweep_memory.json"
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
