"""Tuning a new airframe: the paper's gains against gains tuned for the vehicle, on the
Crazyflie 2.x and the 450 mm preset, with the commands a user runs.

    python benchmarks/vehicles.py            # about 4 minutes on 2 cores

For each vehicle, four gains sets: the paper's, ``quadjax tune --vehicle V --scenario 2
--steps 30 --batch 16 --duration 10`` started from them, the paper's carried to the
vehicle by dynamic similarity (``--gains similar``), and the tuner started from those.
Each flies the same 500 held-out flights of 20 s (``quadjax sweep --seed 777``: gust seeds
and +-40 % inertia draws the tuner never saw), and ``quadjax failure-prob`` of divergence
over 2000 flights of 20 s. Writes
``benchmarks/results/vehicles.json`` (docs/results.md's "Your vehicle" table).
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import quadjax

OUT = Path(__file__).resolve().parent / "results" / "vehicles.json"
VEHICLES = ("crazyflie2", "f450")
TUNE = ["--scenario", "2", "--steps", "30", "--batch", "16", "--duration", "10"]
HELD_OUT = ["--scenario", "2", "--seeds", "500", "--duration", "20", "--seed", "777",
            "--inertia-spread", "0.4"]  # fmt: skip
FAILURE = ["--scenario", "2", "--flights", "2000", "--duration", "20", "--event", "diverged"]


def _cli(*args):
    subprocess.run([sys.executable, "-m", "quadjax", *args], check=True,
                   stdout=subprocess.DEVNULL)  # fmt: skip


def _held_out(folder: Path) -> dict:
    m = quadjax.load_sweep(folder).metrics
    div = np.asarray(m.diverged)
    rms = np.asarray(m.pos_rms)[~div]
    return {"flights": int(div.size), "diverged": int(div.sum()), "pos_rms_mean": float(rms.mean()),
            "pos_rms_p95": float(np.percentile(rms, 95))}  # fmt: skip


def _failure(folder: Path) -> dict:
    r = quadjax.load_failure_probability(folder)
    return {"p": r["p"], "ci_low": r["ci_low"], "ci_high": r["ci_high"], "method": r["method"],
            "flights": r["flights"]}  # fmt: skip


#: The gains sets: (label, where they start, whether the tuner ran from there).
SETS = (("paper", None, False), ("tuned", None, True), ("similar", "similar", False),
        ("similar, tuned", "similar", True))  # fmt: skip


def run_vehicle(v: str, work: Path) -> dict:
    row = {"vehicle": v, "sets": {}}
    for label, start, tuned in SETS:
        folder = work / label.replace(", ", "_")
        gains = [] if start is None else ["--gains", start]
        if tuned:
            _cli("tune", "--vehicle", v, *TUNE, *gains, "--out", str(folder / "tune"))
            gains = ["--gains", str(folder / "tune" / "gains.json")]
        _cli("sweep", "--vehicle", v, *HELD_OUT, *gains, "--out", str(folder / "sweep"))
        _cli("failure-prob", "--vehicle", v, *FAILURE, *gains, "--out", str(folder / "fp"))
        row["sets"][label] = {"held_out": _held_out(folder / "sweep"),
                              "failure": _failure(folder / "fp")}  # fmt: skip
        if tuned:
            row["sets"][label]["gains"] = json.loads((folder / "tune" / "gains.json").read_text())
    return row


def main():
    import jax

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for v in VEHICLES:
            print(f"vehicles: {v}", flush=True)
            rows.append(run_vehicle(v, Path(tmp) / v))
    machine = {"machine": platform.machine(), "jax": jax.__version__, "devices": len(jax.devices())}
    out = {"rows": rows, **machine}
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    for r in rows:
        for label, d in r["sets"].items():
            h = d["held_out"]
            print(f"{r['vehicle']} {label}: {h['diverged']} of {h['flights']} lost, mean rms "
                  f"{h['pos_rms_mean']:.3f} m")  # fmt: skip


if __name__ == "__main__":
    main()
