"""The scalar C loop of scenario 1 (``benchmarks/c_loop/afbc_loop.c``): build it with the
system's C compiler and run it on every core, one process per core, each flying its share
of the flights one at a time. The yardstick of the speed goals (README, Performance).

    python benchmarks/c_reference.py [--flights 512] [--steps 10000]

Prints and returns trajectory-steps per second on all cores; None if no compiler exists.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

SOURCE = Path(__file__).parent / "c_loop" / "afbc_loop.c"
FLAGS = ["-O3", "-march=native"]


def build() -> Path | None:
    """Compile the loop into a temporary folder; None without a C compiler."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return None
    exe = Path(tempfile.mkdtemp(prefix="quadjax-c-")) / "afbc_loop"
    subprocess.run([cc, *FLAGS, "-o", str(exe), str(SOURCE), "-lm"], check=True)
    return exe


def run(exe: Path, flights: int, steps: int, processes: int | None = None) -> dict:
    """``flights`` flights of ``steps`` steps split over ``processes`` (default: every core)."""
    processes = processes or os.cpu_count() or 1
    share = [flights // processes + (i < flights % processes) for i in range(processes)]
    t0 = time.perf_counter()
    procs = [subprocess.Popen([str(exe), str(n), str(steps)], stdout=subprocess.PIPE, text=True)
             for n in share if n]  # fmt: skip
    outs = [p.communicate()[0] for p in procs]
    wall = time.perf_counter() - t0
    if any(p.returncode for p in procs):
        raise RuntimeError(f"the C loop failed: {outs}")
    return {"traj_steps_per_s": flights * steps / wall, "wall_s": wall, "processes": processes,
            "flights": flights, "steps": steps, "flags": " ".join(FLAGS)}  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--flights", type=int, default=512)
    ap.add_argument("--steps", type=int, default=10_000)
    a = ap.parse_args()
    exe = build()
    if exe is None:
        print("no C compiler found")
        return None
    r = run(exe, a.flights, a.steps)
    print(f"scalar C loop, {r['processes']} processes: {r['traj_steps_per_s'] / 1e6:.2f} M "
          f"traj-steps/s ({a.flights} flights x {a.steps} steps in {r['wall_s']:.1f} s)")  # fmt: skip
    return r


if __name__ == "__main__":
    main()
