"""Gain-tuning cost: time per optimisation step and peak memory for B = 16 flights of 10 s
(scenario 2), with and without ``jax.checkpoint`` around every 100-step block.

    python benchmarks/tuning_memory.py [--duration 10] [--batch 16]

Peak memory is XLA's own account of the compiled gradient step (temporaries + arguments +
outputs, ``compiled.memory_analysis()``), which is what rematerialisation changes; the
process's peak RSS is printed beside it. Writes ``benchmarks/results/tuning_memory.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import quadjax
from quadjax._base.compiling import jit
from quadjax.analysis import tuning as tune
from quadjax.analysis.sampling import perturb, sample_factors, trajectory_keys
from quadjax.loop.closed_loop import rollout
from quadjax.params import Saturation, as_arrays


def measure(duration, batch, remat):
    sc = quadjax.build(2, duration=duration)
    cfg = sc.config.replace(record_every=0, saturation=Saturation.SMOOTH)
    params = as_arrays(sc.params)
    gk, _ = trajectory_keys(0, np.arange(batch))
    fac = jnp.asarray(sample_factors(0, np.arange(batch), 0.4), jnp.result_type(float))
    lg = {n: jnp.log(getattr(params.gains, n)) for n in ("c1", "c2", "gamma")}
    opt = optax.adam(0.05)
    w = tune.LossWeights()

    def loss(lg):  # one batch-last rollout of the whole batch
        gains = params.gains._replace(**{n: jnp.exp(v) for n, v in lg.items()})
        p = perturb(params._replace(gains=gains), fac.T)
        _, _, m = rollout(p, gk, sc.ref_fn, cfg, remat=remat)
        return jnp.mean(m.tracking_cost + w.effort * m.effort + w.energy * m.energy_j)

    def step(lg, s):
        l, g = jax.value_and_grad(loss)(lg)
        u, s = opt.update(g, s, lg)
        return optax.apply_updates(lg, u), s, l

    s0 = opt.init(lg)
    t0 = time.perf_counter()
    compiled = jit(step).lower(lg, s0).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    peak = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
    jax.block_until_ready(compiled(lg, s0))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(lg, s0))
        times.append(time.perf_counter() - t0)
    return {"remat": remat, "duration_s": duration, "batch": batch, "compile_s": compile_s,
            "step_s": float(np.median(times)), "xla_peak_bytes": int(peak),
            "rss_peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=16)
    a = ap.parse_args()
    rows = []
    for remat in (True, False):
        r = measure(a.duration, a.batch, remat)
        rows.append(r)
        print(f"remat={remat!s:5}: {r['step_s']:.2f} s per step (compile {r['compile_s']:.1f} s), "
              f"XLA peak {r['xla_peak_bytes'] / 2**20:.0f} MiB, process RSS {r['rss_peak_mib']:.0f} MiB")  # fmt: skip
    out = {"machine": platform.machine(), "jax_version": jax.__version__,
           "dtype": str(jnp.result_type(float)), "devices": [str(d) for d in jax.devices()], "rows": rows}  # fmt: skip
    path = Path(__file__).parent / "results" / "tuning_memory.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
