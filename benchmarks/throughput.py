"""Sweep throughput (trajectory-steps per second) against batch size, scenarios 1 and 2,
float32 and float64, compile time apart from steady state; plus the end-to-end 1000-seed
x 60 s scenario-2 sweep of the performance goal, and the NumPy baseline.

    python benchmarks/throughput.py            # full table (a few minutes on 2 cores)
    python benchmarks/throughput.py --quick    # small sizes

Writes ``benchmarks/results/throughput_<machine>.json`` and ``.png``. Every CPU core is
exposed as a JAX device (as the CLI does) unless XLA_FLAGS is set.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent
RESULTS = HERE / "results"


def _measure(dtype_name, batches, scenarios, duration, end_to_end):
    import jax

    import quadjax
    from quadjax.sweep import SweepSpec, run_sweep

    rows = []
    for scenario in scenarios:
        sc = quadjax.build(scenario, duration=duration)
        for b in batches:
            r = run_sweep(sc, SweepSpec(2 * b, 0.4), chunk=b)
            p = r["summary"]["performance"]
            rows.append({"scenario": scenario, "dtype": dtype_name, "batch": b,
                         "traj_steps_per_s": p["traj_steps_per_s"], "compile_s": p["compile_s"],
                         "diverged": r["summary"]["diverged"]})  # fmt: skip
            print(f"  scenario {scenario} {dtype_name} batch {b:5d}: "
                  f"{p['traj_steps_per_s'] / 1e6:6.2f} M traj-steps/s, compile {p['compile_s']:.1f} s",
                  flush=True)  # fmt: skip
    e2e = None
    if end_to_end:
        sc = quadjax.build(2, duration=60.0)
        t0 = time.perf_counter()
        r = run_sweep(sc, SweepSpec(1000, 0.4), chunk=1000)
        wall = time.perf_counter() - t0
        p = r["summary"]["performance"]
        e2e = {"wall_s": wall, "compile_s": p["compile_s"], "traj_steps_per_s": p["traj_steps_per_s"],
               "diverged": r["summary"]["diverged"]}  # fmt: skip
        print(f"  1000 seeds x 60 s, scenario 2, {dtype_name}: {wall:.1f} s wall incl. compile "
              f"({p['compile_s']:.1f} s), {p['traj_steps_per_s'] / 1e6:.2f} M traj-steps/s", flush=True)  # fmt: skip
    return {"rows": rows, "end_to_end": e2e, "devices": [str(d) for d in jax.local_devices()],
            "jax_version": jax.__version__}  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    batches = [64, 256] if a.quick else [64, 256, 1024, 4096, 8192]
    duration = 0.5 if a.quick else 2.0
    if a.child:
        out = _measure(
            a.child, batches, (1, 2), duration, end_to_end=not a.quick and a.child == "float32"
        )
        print("RESULT " + json.dumps(out))
        return
    env = dict(os.environ)
    if "xla_force_host_platform_device_count" not in env.get("XLA_FLAGS", ""):
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count()}"
        ).strip()
    results = {"machine": f"{platform.machine()} {platform.processor()}".strip(),
               "cpu_count": os.cpu_count(), "python": platform.python_version(), "runs": {}}  # fmt: skip
    for dtype_name, x64 in (("float32", "0"), ("float64", "1")):
        print(f"{dtype_name}:", flush=True)
        proc = subprocess.run([sys.executable, __file__, "--child", dtype_name] + (["--quick"] if a.quick else []),
                              env=dict(env, JAX_ENABLE_X64=x64), capture_output=True, text=True, check=True)  # fmt: skip
        for line in proc.stdout.splitlines():
            if line.startswith("RESULT "):
                results["runs"][dtype_name] = json.loads(line[7:])
            else:
                print(line)
    sys.path.insert(0, str(HERE))
    from numpy_baseline import rollout_numpy

    rollout_numpy(5, batch=1024)
    t0 = time.perf_counter()
    rollout_numpy(300, batch=1024)
    results["numpy_baseline_traj_steps_per_s"] = 1024 * 300 / (time.perf_counter() - t0)
    print(
        f"numpy baseline (batch 1024, float64): {results['numpy_baseline_traj_steps_per_s'] / 1e6:.3f} M traj-steps/s"
    )
    RESULTS.mkdir(exist_ok=True)
    tag = "quick" if a.quick else "full"
    path = RESULTS / f"throughput_{tag}.json"
    path.write_text(json.dumps(results, indent=2) + "\n")
    _plot(results, RESULTS / f"throughput_{tag}.png")
    print(f"wrote {path}")


def _plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for dtype_name, run in results["runs"].items():
        for scenario in (1, 2):
            rows = [r for r in run["rows"] if r["scenario"] == scenario]
            ax.plot([r["batch"] for r in rows], [r["traj_steps_per_s"] / 1e6 for r in rows], "o-",
                    label=f"scenario {scenario}, {dtype_name}")  # fmt: skip
    ax.axhline(
        results["numpy_baseline_traj_steps_per_s"] / 1e6, color="k", ls="--", label="NumPy baseline"
    )
    ax.set_xscale("log", base=2)
    ax.set_xlabel("batch (trajectories per compiled chunk)")
    ax.set_ylabel("M trajectory-steps / s")
    ax.set_title(f"quadjax sweep throughput, {results['cpu_count']} CPU cores")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
