"""How many line-search trials a worst-case search should fly a start: the worst flight
found at equal budgets, for 5 (the default, ``falsification.TRIALS``), 6 and 7 trials.

Scenario 2, the paper's gains, inertia spread 0.4, 10 s flights, beta 4.75: ``max_tilt``
and ``divergence`` around the origin (seeds 0-2), and ``max_tilt`` around draws (radius
2, seeds 7-9), each at budgets 320, 512 (the command's default) and 640. More trials a
step spend more of the budget on forward flights, which cost less than a gradient, but
leave fewer ascent steps, and how a budget divides into steps depends on the count
(``WorstCaseSpec.steps``): the table shows the steps and the flights spent with each
margin. Steady wall times are printed for reference and are not the point (this
machine's hour moves them more than the trials do).

    python benchmarks/worst_case_trials.py [--trials 5,6,7] [--budgets 320,512,640]

Writes results/worst_case_trials.json (about 6 minutes on 2 cores). The loops flag is
the worst-case command's at its largest batch here (``compiling.step_loops_flag`` for 40
flights a device, as ``cli.runtime.gradient_loops_flag`` sizes it), every CPU core a
device.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

from quadjax._base import compiling  # noqa: E402 - sets no backend

os.environ.setdefault(
    "XLA_FLAGS",
    f"--xla_force_host_platform_device_count={os.cpu_count()} {compiling.step_loops_flag(40)}",
)

import jax  # noqa: E402

import quadjax  # noqa: E402
from quadjax._base import files  # noqa: E402
from quadjax.analysis import falsification as W  # noqa: E402

HERE = Path(__file__).parent / "results"
CASES = (
    ("origin", "max_tilt", {}, (0, 1, 2)),
    ("origin", "divergence", {}, (0, 1, 2)),
    ("draws", "max_tilt", {"radius": 2.0}, (7, 8, 9)),
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default="5,6,7")
    ap.add_argument("--budgets", default="320,512,640")
    ap.add_argument("--out", default=str(HERE / "worst_case_trials.json"))
    a = ap.parse_args(argv)
    trials = [int(t) for t in a.trials.split(",")]
    budgets = [int(b) for b in a.budgets.split(",")]
    sc = quadjax.build(2, duration=10)
    for t in trials:  # compile each trial count's forward batch, and the gradient, once
        W.search(sc, W.WorstCaseSpec(budget=min(budgets), trials=t, seed=99))
    rows = []
    for around, margin, extra, seeds in CASES:
        for budget in budgets:
            for seed in seeds:
                for t in trials:
                    spec = W.WorstCaseSpec(margin=margin, around=around, budget=budget,
                                           trials=t, seed=seed, **extra)  # fmt: skip
                    w = W.search(sc, spec)
                    row = {"around": around, "margin_name": margin, "budget": budget,
                           "seed": seed, "trials": t, "steps": spec.steps,
                           "explore": spec.explore_count, "flights": w.flights,
                           "margin": w.margin, "diverged": w.diverged,
                           "steady_s": w.wall_s - w.compile_s}  # fmt: skip
                    rows.append(row)
                    print(f"{around:6s} {margin:10s} budget {budget:4d} seed {seed} trials {t}: "
                          f"{w.margin:8.3f}{' diverged' if w.diverged else '':9s} "
                          f"{spec.steps} steps, {w.flights} flights, "
                          f"{row['steady_s']:.2f} s steady", flush=True)  # fmt: skip
    out = {"machine": {"platform": platform.platform(), "jax": jax.__version__,
                       "devices": len(jax.devices())},
           "scenario": 2, "duration": 10.0, "beta": 4.75, "inertia_spread": 0.4,
           "rows": rows}  # fmt: skip
    files.write_json(a.out, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
