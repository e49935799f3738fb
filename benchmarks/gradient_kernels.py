"""The kernels of a worst-case search's gradient, loop by loop, and its time a call.

Compiles the search's gradient (``falsification.margin_and_grad_quick``, the program a
search of the default budget compiles: scenario 2, 16 starts split over the CPU's cores,
the command's loops flag for its 8 gradients and 40 trials a device, as
``benchmarks/worst_case_trials.py`` sets it) and counts, in each
loop of the compiled program, the instructions its body runs a trip: fusions, copies and
the rest (parameters, tuple reads and constants left out), the fusions by the operation
at their root. Then times calls of it (the best and the median), at the origin and at a
push of 0.3 a normal, alternated.

    python benchmarks/gradient_kernels.py              # 10 s flights (about a minute)
    python benchmarks/gradient_kernels.py --duration 1

Writes ``benchmarks/results/gradient_kernels.json`` (docs/performance.md#worst-case-gradient).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import re
import sys
import time
from pathlib import Path

from quadjax._base import compiling  # noqa: E402 - sets no backend

#: the command's layout and loops flag at its defaults: every core a device, sized for
#: the 40 trials a device (``cli.runtime.gradient_loops_flag``)
os.environ.setdefault(
    "XLA_FLAGS",
    f"--xla_force_host_platform_device_count={os.cpu_count()} {compiling.step_loops_flag(40)}",
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from hlo_text import computations, op  # noqa: E402 - beside this script

from quadjax._base import files  # noqa: E402
from quadjax._base.sharding import shard_last  # noqa: E402
from quadjax.analysis import falsification as F  # noqa: E402
from quadjax.loop import disturbance as dist  # noqa: E402
from quadjax.loop.closed_loop import block_length  # noqa: E402
from quadjax.loop.scenarios import build  # noqa: E402
from quadjax.params import as_arrays  # noqa: E402

RESULTS = Path(__file__).parent / "results"
TRIVIAL = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}


def loops(hlo: str) -> list[dict]:
    """Every while loop of ``hlo``: its trip count, what JAX named it, and its body's
    instructions a trip."""
    comps, out = computations(hlo)[0], []
    for line in hlo.splitlines():
        if " while(" not in line:
            continue
        body = re.search(r"body=%?([\w.\-]+)", line).group(1)
        name = re.search(r'op_name="([^"]+)"', line)
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
        ops, roots = collections.Counter(), collections.Counter()
        for inst in comps.get(body, []):
            kind = op(inst)
            if kind is None or kind in TRIVIAL:
                continue
            ops[kind] += 1
            callee = re.search(r"calls=%?([\w.\-]+)", inst) if kind == "fusion" else None
            root = [r for r in comps.get(callee.group(1), []) if "ROOT" in r] if callee else []
            if root:
                roots[op(root[0]) or "?"] += 1
        out.append({"name": name.group(1) if name else body, "trips": int(trips.group(1)) if trips else None,
                    "instructions": sum(ops.values()), "by_op": dict(ops.most_common()),
                    "fusion_roots": dict(roots.most_common())})  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--starts", type=int, default=16)
    ap.add_argument("--calls", type=int, default=8)
    ap.add_argument("--out", default=str(RESULTS / "gradient_kernels.json"))
    a = ap.parse_args(argv)
    sc = build(2, duration=a.duration)
    params, cfg = as_arrays(sc.params), sc.config.replace(record_every=0)
    spreads = jnp.asarray(F.WorstCaseSpec().spreads, jnp.result_type(float))
    origin = dist.zeros(params, cfg, (a.starts,))
    static = {"ref_fn": sc.ref_fn, "config": cfg, "name": "max_tilt"}
    names = F.leaf_names(origin)
    key = jax.random.key(0)
    at = {
        "origin": {n: getattr(origin, n) for n in names},
        "push 0.3": {
            n: 0.3 * jax.random.normal(jax.random.fold_in(key, i), getattr(origin, n).shape)
            for i, n in enumerate(names)
        },
    }
    s0 = shard_last(jnp.zeros((4, a.starts), spreads.dtype))
    t0 = time.perf_counter()
    grad = F.margin_and_grad_quick.lower(shard_last(at["origin"]), s0, params, spreads, origin,
                                         **static).compile()  # fmt: skip
    compile_s = time.perf_counter() - t0
    found = loops(grad.as_text())
    times = {k: [] for k in at}
    for _ in range(a.calls + 1):
        for k, u in at.items():
            u = shard_last(u)
            t = time.perf_counter()
            jax.block_until_ready(grad(u, s0, params, spreads, origin))
            times[k].append(time.perf_counter() - t)
    times = {k: v[1:] for k, v in times.items()}  # the first calls warm up
    # the loops of steps: a block's steps, inside the loops of blocks
    steps = [lp for lp in found if lp["trips"] == block_length(cfg) and "while/body" in lp["name"]]
    print(f"gradient of {a.starts} starts x {a.duration:g} s, {len(jax.devices())} devices, "
          f"compiled in {compile_s:.1f} s")  # fmt: skip
    for lp in found:
        print(
            f"  {lp['name'][-70:]}: {lp['trips']} trips, {lp['instructions']} a trip "
            f"({lp['by_op'].get('fusion', 0)} fusions, {lp['by_op'].get('copy', 0)} copies)"
        )
    print(
        f"  the loops of steps: {sum(lp['instructions'] for lp in steps)} instructions a time step"
    )
    for k, v in times.items():
        print(f"  {k}: best {min(v) * 1e3:.0f} ms, median {np.median(v) * 1e3:.0f} ms a call")
    out = {"machine": {"platform": platform.platform(), "jax": jax.__version__,
                       "devices": len(jax.devices())}, "dtype": str(spreads.dtype), "duration": a.duration,
           "starts": a.starts, "compile_s": compile_s, "loops": found,
           "step_loop_instructions": sum(lp["instructions"] for lp in steps),
           "call_s": {k: {"best": min(v), "median": float(np.median(v)), "all": v}
                      for k, v in times.items()}}  # fmt: skip
    files.write_json(a.out, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
