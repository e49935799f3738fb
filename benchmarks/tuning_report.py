"""Tuning methods and losses at an equal budget, on held-out draws (issue: tuning depth).

Runs, each ``--steps`` steps of ``--batch`` flights of ``--duration`` s on scenario 2 (the
check's size is the default: 30 x 16 x 10 s), with the same seeds:

- adam, CMA-ES and random search on the mean loss, and adam on CVaR (worst 20 %), on the
  AFBC's default set (c1, c2, gamma and the observer's k1, k2);
- the same four with sensor noise and rotor lag on in training at the cited defaults
  (``cited``), and adam at the stress level (``harsh``: 3x the noise, 50 ms lag);
- adam on c1, c2, gamma alone, and with the robust-term rate eta added;
- adam on the mixture of scenarios 2 and 3.

Every tuned set and the paper's gains fly the same ``--held-out`` flights (seed 4242,
spread 0.4) at every realism level (quadjax.analysis.tuning_report.REALISM), and scenarios 1-3 at
full length (``--across`` held-out flights of scenario 2, 60 s). Writes results/tuning_report.json, .png and prints a
table. ``python benchmarks/tuning_report.py`` (about 30 min on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax

from quadjax._base import files
from quadjax.analysis.tuning_report import Run, run_report
from quadjax.app import plotting

C_ONLY = ("c1", "c2", "gamma")
BIG = ("c1", "c2", "gamma", "k1", "k2", "eta")

RUNS = [
    Run("adam mean"), Run("adam cvar0.2", cvar=0.2), Run("cmaes mean", method="cmaes"),
    Run("random mean", method="random"),
    Run("adam mean cited", realism="cited"), Run("adam cvar0.2 cited", cvar=0.2, realism="cited"),
    Run("cmaes mean cited", method="cmaes", realism="cited"),
    Run("random mean cited", method="random", realism="cited"),
    Run("adam mean harsh", realism="harsh"),
    Run("adam mean c-only", names=C_ONLY), Run("adam mean +eta", names=BIG),
    Run("adam mean sc2,3", scenarios=(2, 3)),
]  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--held-out", type=int, default=1000)
    p.add_argument("--across", type=int, default=1000,
                   help="held-out scenario-2 flights (60 s) of the scenarios 1-3 table")  # fmt: skip
    p.add_argument("--only", default=None, help="comma-separated run labels")
    p.add_argument("--plot-only", action="store_true",
                   help="redraw the figure from the saved JSON (no runs)")  # fmt: skip
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "tuning_report"))
    a = p.parse_args(argv)
    out = Path(a.out)
    if a.plot_only:
        rep = json.loads(out.with_suffix(".json").read_text())
        files.save_figure(plotting.tuning_report_figure(rep), out.with_suffix(".png"))
        print(f"wrote {out.with_suffix('.png')}")
        return 0
    runs = [r for r in RUNS if a.only is None or r.label in a.only.split(",")]
    t0 = time.perf_counter()
    rep = run_report(runs, steps=a.steps, batch=a.batch, duration=a.duration,
                     held_out_count=a.held_out, across_count=a.across, progress=True)  # fmt: skip
    rep["machine"] = {"platform": platform.platform(), "processor": platform.processor(),
                      "jax": jax.__version__, "dtype": str(jax.numpy.result_type(float)),
                      "devices": [str(d) for d in jax.devices()],
                      "wall_s": time.perf_counter() - t0}  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    files.write_json(out.with_suffix(".json"), rep)
    files.save_figure(plotting.tuning_report_figure(rep), out.with_suffix(".png"))
    levels = list(rep["paper"])
    print(f"{'run':>20} " + " ".join(f"{'mean / worst decile ' + k + ' [m]':>30}" for k in levels)
          + f" {'diverged':>10} {'energy off [J]':>15} {'wall [s]':>9}")  # fmt: skip
    rows = [("paper", rep["paper"], None)] + [(r["label"], r["held_out"], r) for r in rep["runs"]]
    for label, h, r in rows:
        cells = " ".join(f"{h[k]['mean']:21.4f} / {h[k]['worst_decile']:.4f}" for k in levels)
        div = "/".join(str(h[k]["diverged"]) for k in levels)
        print(f"{label:>20} {cells} {div:>10} {h['off']['energy_j']:15.2f} "
              f"{(r or {}).get('wall_s', 0):9.0f}")  # fmt: skip
    if rep["across_paper"]:
        print("\nacross scenarios: position rms [m] (max tilt [deg]); scenario 2: held-out mean "
              f"/ worst decile of {a.across} flights of 60 s")  # fmt: skip
        rows = [("paper", rep["across_paper"])] + [(r["label"], r["across"]) for r in rep["runs"]]
        for label, x in rows:
            s1, s2, s3 = x["scenario1"], x["scenario2"], x["scenario3"]
            print(f"{label:>20}  sc1 {s1['pos_rms']:.4f} ({s1['max_tilt_deg']:.1f})  sc2 "
                  f"{s2['mean']:.4f} / {s2['worst_decile']:.4f} ({s2['diverged']} div)  sc3 "
                  f"{s3['pos_rms']:.4f} ({s3['max_tilt_deg']:.1f}{', diverged' if s3['diverged'] else ''})")  # fmt: skip
    print(f"wrote {out.with_suffix('.json')} and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
