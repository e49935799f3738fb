"""The tuning batch from measurement: the gradient noise scale of the README's tuning
problem and the step's cost against its batch, and the batch that reaches a given loss in
the least wall time (:mod:`quadjax.analysis.tuning.noise`).

    python benchmarks/tune_batch.py [--duration 10] [--count 128] [--batches 16,64,128]

- the noise scale B_noise = tr(Sigma) / |G|^2 of the per-flight gradients (scenario 2, the
  tunable AFBC gains, ``TuneSpec()``'s draws) at the paper's gains and at the tuned gains
  of ``results/tuned_gains_scenario2.json``, with 90 % bootstrap intervals;
- the step time t(B) of the per-flight gradient (what an adam step costs, less optax's
  update) at each batch, split over every core as the CLI splits a large batch (here at
  every batch, so that one line fits), compile time apart, and the line a + b B;
- B* = sqrt(a B_noise / b) and the model's wall time to a given loss against the batch.

Writes ``results/tune_batch.json`` and ``results/tune_batch.png``. About 5 minutes on 2
cores at the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

# the CLI's layout: every core a device, the step's flights split over them
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import quadjax  # noqa: E402
from quadjax.analysis import tuning as tune  # noqa: E402
from quadjax.analysis.tuning import methods  # noqa: E402
from quadjax.analysis.tuning.methods import flight_gradients  # noqa: E402

HERE = Path(__file__).parent / "results"


def _step_time(sc, batch, repeats=3):
    """Compile seconds and the median steady seconds of one batch's per-flight gradients."""
    log_gains, legs, static = tune.first_flights(sc, count=batch)
    t0 = time.perf_counter()
    jax.block_until_ready(flight_gradients(log_gains, legs, **static))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(flight_gradients(log_gains, legs, **static))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times))


def _noise_row(label, sc, count):
    t0 = time.perf_counter()
    ns = tune.gradient_noise(sc, count=count)
    row = {"gains": label, "b_noise": ns.b_noise, "interval": list(ns.interval),
           "level": ns.level, "trace_cov": ns.trace_cov, "grad_sq": ns.grad_sq,
           "flights": ns.flights, "seconds": time.perf_counter() - t0}  # fmt: skip
    print(f"  noise scale at the {label} gains: B_noise = {ns.b_noise:.1f} flights "
          f"(90 % {ns.interval[0]:.1f} .. {ns.interval[1]:.1f}) from {ns.flights} flights",
          flush=True)  # fmt: skip
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--count", type=int, default=128, help="flights of the noise estimate")
    ap.add_argument("--batches", default="16,64,128", help="batches whose step time is fit")
    a = ap.parse_args(argv)
    batches = [int(x) for x in a.batches.split(",")]
    methods.SPLIT_MIN_FLIGHTS = 1  # the split step at every batch: one line to fit
    print(f"tuning batch: scenario 2, {a.duration:g} s flights, jax {jax.__version__}, "
          f"{jnp.result_type(float)} on {len(jax.devices())} {jax.default_backend()} "
          "device(s)", flush=True)  # fmt: skip
    sc = quadjax.build(2, duration=a.duration)
    rows = [_noise_row("paper's", sc, a.count)]
    tuned = HERE / "tuned_gains_scenario2.json"
    if tuned.exists():
        rows.append(_noise_row("tuned", quadjax.build(2, duration=a.duration,
                                                      gains=quadjax.load_gains(tuned)), a.count))  # fmt: skip
    steps = []
    for b in batches:
        compile_s, step_s = _step_time(sc, b)
        steps.append({"batch": b, "step_s": step_s, "compile_s": compile_s})
        print(f"  batch {b:4d}: {step_s:.2f} s per step (first {compile_s:.1f} s, compile "
              f"included)", flush=True)  # fmt: skip
    fixed, per_flight = tune.step_cost([s["batch"] for s in steps], [s["step_s"] for s in steps])
    print(f"  step time {fixed:.2f} s + {1e3 * per_flight:.1f} ms per flight", flush=True)
    best = []
    for r in rows:
        lo, hi = r["interval"]
        b_star = [tune.best_batch(x, fixed, per_flight) if np.isfinite(x) and x > 0 else None
                  for x in (r["b_noise"], lo, hi)]  # fmt: skip
        best.append({"gains": r["gains"], "best_batch": b_star[0], "interval": b_star[1:]})
        print(f"  best batch at the {r['gains']} gains: {b_star[0]:.0f} flights (from the "
              f"interval of B_noise: {b_star[1] or float('nan'):.0f} .. "
              f"{b_star[2] or float('inf'):.0f})", flush=True)  # fmt: skip
    out = {
        "machine": {"processor": platform.processor() or platform.machine(),
                    "platform": platform.platform(), "jax": jax.__version__,
                    "dtype": str(jnp.result_type(float)), "backend": jax.default_backend(),
                    "devices": len(jax.devices())},
        "scenario": 2, "duration": a.duration, "noise": rows, "steps": steps,
        "step_cost": {"fixed_s": fixed, "per_flight_s": per_flight}, "best": best,
    }  # fmt: skip
    HERE.mkdir(exist_ok=True)
    (HERE / "tune_batch.json").write_text(json.dumps(out, indent=2))
    _figure(rows, fixed, per_flight)
    print(f"wrote {HERE / 'tune_batch.json'} and tune_batch.png")
    return 0


def _figure(rows, fixed, per_flight):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.geomspace(2, 2048, 200)
    fig, ax = plt.subplots(figsize=(7, 4))
    for r, color in zip(rows, ("tab:blue", "tab:orange"), strict=False):
        if not np.isfinite(r["b_noise"]):
            continue
        b_star = tune.best_batch(r["b_noise"], fixed, per_flight)
        ax.plot(grid, tune.relative_time(grid, r["b_noise"], fixed, per_flight), color=color,
                label=f"{r['gains']} gains: B_noise {r['b_noise']:.0f}, B* {b_star:.0f}")  # fmt: skip
        ax.axvline(b_star, color=color, ls=":", lw=1)
    ax.axvline(tune.TuneSpec().batch, color="k", lw=1, label=f"default {tune.TuneSpec().batch}")
    ax.set_xscale("log")
    ax.set_ylim(0.9, 4)
    ax.set_xlabel("flights per tuning step B")
    ax.set_ylabel("wall time to a given loss / least")
    ax.set_title(f"Tuning batch: step {fixed:.2f} s + {1e3 * per_flight:.1f} ms per flight")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "tune_batch.png", dpi=120)


if __name__ == "__main__":
    raise SystemExit(main())
