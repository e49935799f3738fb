"""Where a step's time goes: the compiled closed-loop step of a sweep chunk, profiled.

Prints and saves (``results/profile_step.json``, ``profile_step_scenarioN.json`` for
scenario N > 1):

- the fused loops per step: the fusions (and other kernels) of the scan body's HLO after
  optimisation, by kind;
- the fixed cost per step: steady-state seconds per step at B = 64 and B = 128 (a step
  that costs the same at both is overhead, not work);
- the cost per flight-step at B = 4096, in nanoseconds and in cycles of this CPU's clock
  (``/proc/cpuinfo``), of the wall clock and of all the cores busy (XLA splits a large
  kernel over the cores, so one device uses more than one);
- whether the hot loops vectorise: the share of the step's LLVM IR functions that hold
  vector instructions (``<N x float>``), from XLA's dump;
- each kernel's share of the step's time (``jax.profiler``'s trace of one run at B =
  4096): the kernels run once per step and once per block of steps, the largest with
  their operations;
- with wind, the gust draws alone (``quadjax._base.rng``), per flight-step at B = 4096:
  their Threefry words, the words' map to normals, and both, each its own compiled
  program, against the step's cost per flight-step measured beside them.

``python benchmarks/profile_step.py [--scenario 1] [--duration 2]`` (about 2 minutes on 2
cores). Compile time is reported apart from the steady state; the machine is noisy, so read
the fixed and per-flight costs as ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

DUMP = Path(tempfile.mkdtemp(prefix="quadjax-xla-dump-"))
os.environ["XLA_FLAGS"] = (
    f"{os.environ.get('XLA_FLAGS', '')} --xla_dump_to={DUMP} --xla_dump_hlo_as_text "
    "--xla_force_host_platform_device_count=1"
).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from hlo_text import computations  # noqa: E402 - beside this script

import quadjax  # noqa: E402
from quadjax._base import rng  # noqa: E402
from quadjax._base.compiling import jit  # noqa: E402
from quadjax.analysis.sampling import sample_factors, trajectory_keys  # noqa: E402
from quadjax.loop.closed_loop import perturb, rollout_jit  # noqa: E402
from quadjax.models import wind  # noqa: E402
from quadjax.params import as_arrays  # noqa: E402

HERE = Path(__file__).parent / "results"


def _cpu_mhz() -> float | None:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    mhz = [float(m) for m in re.findall(r"cpu MHz\s*:\s*([\d.]+)", text)]
    return float(np.mean(mhz)) if mhz else None


def _batch(sc, b):
    params = as_arrays(sc.params)
    keys, _ = trajectory_keys(0, np.arange(b))
    fac = jnp.asarray(sample_factors(0, np.arange(b), 0.4).T, jnp.result_type(float))
    return perturb(params, fac), keys


def _compiled(sc, p, k):
    """The flight compiled as a sweep's chunks are (``quadjax._base.compiling``'s options)."""
    return rollout_jit.lower(p, k, sc.ref_fn, sc.config).compile()


def _time(sc, b, repeats=3):
    p, k = _batch(sc, b)
    t0 = time.perf_counter()
    compiled = _compiled(sc, p, k)
    jax.block_until_ready(compiled(p, k))
    compile_s = time.perf_counter() - t0
    best, cpu = _best(lambda pk: compiled(*pk), (p, k), repeats)
    # XLA splits a large kernel over the CPU's cores (its outer dimension, in partitions),
    # and the thread pool's idle threads spin: ``cpu`` is the cores busy on average during
    # the best run, so that the cost per flight-step can be read per busy core too
    return compile_s, best / sc.config.n_steps, cpu  # seconds per step, busy cores


def _step_kernels(sc, b) -> dict:
    """Kernels of the step: the optimised HLO's computation with the most fusions is the
    scan body of a block of steps' inner loop; its fusions and wrapped single ops, by kind."""
    p, k = _batch(sc, b)
    comps, entry = computations(_compiled(sc, p, k).as_text())
    # the entry computation (outside every loop) can hold more fusions than the step
    body = max(
        (c for c in comps if c != entry), key=lambda c: sum(" fusion(" in x for x in comps[c])
    )
    kinds = {}
    for line in comps[body]:
        m = re.search(r" fusion\(.*kind=(k\w+)", line)
        kind = m.group(1) if m else ("wrapped op" if "calls=%wrapped_" in line else None)
        if kind:
            kinds[kind] = kinds.get(kind, 0) + 1
    return {"step_computation": body, "kernels_in_step": kinds,
            "kernels_total": sum(kinds.values())}  # fmt: skip


def _kernel_shares(sc, b, top=15) -> dict:
    """Each kernel's share of the step's time, from ``jax.profiler``'s trace of one run
    (Perfetto JSON): the kernels that run once per step (their call count is the flight's
    steps) and once per block of steps (the gust draws), with their cost per flight-step
    in nanoseconds and their operations (from the compiled HLO). The trace adds its own
    overhead to every kernel, so read shares, not absolute times."""
    import collections
    import gzip

    p, k = _batch(sc, b)
    compiled = _compiled(sc, p, k)
    jax.block_until_ready(compiled(p, k))
    trace_dir = Path(tempfile.mkdtemp(prefix="quadjax-trace-"))
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        jax.block_until_ready(compiled(p, k))
    events = json.load(gzip.open(next(trace_dir.rglob("*.json.gz"))))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            total[e["name"]] += e["dur"]
            calls[e["name"]] += 1
    hlo = compiled.as_text()

    def ops(name):
        m = re.search("%" + re.escape(name) + r" = .*?calls=%([\w.\-]+)", hlo)
        if not m:
            return {}
        body = hlo.split("%" + m.group(1) + " ", 1)[1].split("\n}", 1)[0]
        found = re.findall(r"= \w+\[[\d,]*\][^ ]* ([a-z\-]+)\(", body)
        skip = {"parameter", "broadcast", "constant", "bitcast", "slice"}
        return dict(collections.Counter(x for x in found if x not in skip).most_common(8))

    n = sc.config.n_steps
    rows = {}
    for label, count in (("per step", n), ("per block", n // 100)):
        names = [x for x in total if calls[x] == count]
        us = sum(total[x] for x in names)
        rows[label] = {
            "kernels": len(names),
            "ns_per_flight_step": 1e3 * us / (n * b),
            "top": [{"kernel": x, "share": total[x] / us, "ns_per_flight_step": 1e3 * total[x] / (n * b),
                     "ops": ops(x)} for x in sorted(names, key=total.get, reverse=True)[:top]],
        }  # fmt: skip
    return rows


def _best(f, x, repeats=5) -> tuple:
    """``(seconds, cores busy)`` of the best of ``repeats`` calls of the compiled ``f(x)``."""
    jax.block_until_ready(f(x))
    best, cores = np.inf, np.nan
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(x))
        wall = time.perf_counter() - t0
        if wall < best:
            best, cores = wall, (time.process_time() - c0) / wall
    return best, cores


def _draw_costs(b: int, steps: int = 500) -> dict:
    """The gust draws of ``steps`` steps of ``b`` flights, as a block draws them
    (:func:`quadjax._base.rng.block_normals`, ``wind.N_STATES`` normals a step), in three
    compiled programs: the words (:func:`~quadjax._base.rng.counter_words`), their map to
    normals (:func:`~quadjax._base.rng.normals_from_bits`, on the words precomputed) and
    both. Per flight-step: nanoseconds of the wall clock, and of the cores busy (XLA's idle
    threads spin, so read it as an upper bound)."""
    keys = jax.random.split(jax.random.key(0), b)
    ks = jnp.arange(steps, dtype=jnp.int32)[:, None]
    n, dtype = wind.N_STATES, jnp.result_type(float)
    wide = jnp.finfo(dtype).bits == 64
    words_of = jit(lambda k: jnp.stack(rng.counter_words(k, ks, n, wide), axis=1))
    map_of = jit(lambda w: jnp.stack([rng.normals_from_bits(w[:, i], dtype) for i in range(n)], 1))
    both_of = jit(lambda k: rng.block_normals(k, 0, steps, n, dtype))
    words = words_of(keys)
    parts = {"words": (words_of, keys), "map": (map_of, words), "both": (both_of, keys)}
    out = {}
    for name, (f, x) in parts.items():
        s, cores = _best(f, x)
        ns = 1e9 * s / (steps * b)
        out[name] = {"ns_per_flight_step": ns, "cores_busy": cores, "core_ns": ns * cores}
    return out


def _vectorised() -> dict:
    ir = sorted(DUMP.glob("*.ll")) + sorted(DUMP.glob("*ir-with-opt*"))
    functions = vector = 0
    for path in ir:
        for fn in re.split(r"\ndefine ", path.read_text(errors="ignore"))[1:]:
            functions += 1
            vector += bool(re.search(r"<\d+ x (float|double)>", fn))
    return {"ir_files": len(ir), "functions": functions, "with_vector_ops": vector,
            "share": vector / functions if functions else None}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=int, default=1)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument(
        "--out",
        default=None,
        help="default results/profile_step.json, or profile_step_scenarioN.json",
    )
    a = ap.parse_args(argv)
    if a.out is None:
        name = "profile_step" + ("" if a.scenario == 1 else f"_scenario{a.scenario}")
        a.out = str(HERE / f"{name}.json")
    sc = quadjax.build(a.scenario, duration=a.duration, record_every=0)
    mhz = _cpu_mhz()
    rows = {}
    for b in (64, 128, 4096):
        compile_s, per_step, cores = _time(sc, b)
        rows[b] = {"compile_s": compile_s, "s_per_step": per_step,
                   "ns_per_flight_step": 1e9 * per_step / b, "cores_busy": cores}  # fmt: skip
        print(
            f"B = {b:5d}: {1e6 * per_step:8.1f} us per step, "
            f"{rows[b]['ns_per_flight_step']:7.1f} ns per flight-step, {cores:.2f} cores busy "
            f"(compile {compile_s:.1f} s)"
        )
    kernels = _step_kernels(sc, 4096)
    shares = _kernel_shares(sc, 4096)
    draws = _draw_costs(4096) if sc.config.wind else None
    out = {
        "machine": {"platform": platform.platform(), "cpu_mhz": mhz,
                    "jax": jax.__version__, "dtype": str(jnp.result_type(float))},
        "scenario": a.scenario, "duration": a.duration, "batches": rows, **kernels,
        "fixed_cost_us_per_step": 1e6 * min(rows[64]["s_per_step"], rows[128]["s_per_step"]),
        "cycles_per_flight_step_4096": None if mhz is None else
        rows[4096]["ns_per_flight_step"] * mhz / 1e3,
        "core_cycles_per_flight_step_4096": None if mhz is None else
        rows[4096]["ns_per_flight_step"] * rows[4096]["cores_busy"] * mhz / 1e3,
        "vectorisation": _vectorised(),
        "kernel_shares_4096": shares,
        "gust_draws_4096": draws,
    }  # fmt: skip
    print(
        f"kernels in the step ({kernels['step_computation']}): {kernels['kernels_total']}, "
        f"{kernels['kernels_in_step']}"
    )
    print(
        f"fixed cost: {out['fixed_cost_us_per_step']:.1f} us per step (B = 64 and 128: "
        f"{1e6 * rows[64]['s_per_step']:.1f}, {1e6 * rows[128]['s_per_step']:.1f})"
    )
    if mhz:
        print(
            f"B = 4096: {out['cycles_per_flight_step_4096']:.0f} cycles per flight-step at "
            f"{mhz:.0f} MHz, {out['core_cycles_per_flight_step_4096']:.0f} of all busy cores"
        )
    v = out["vectorisation"]
    print(
        f"LLVM IR functions with vector instructions: {v['with_vector_ops']} of "
        f"{v['functions']} ({v['ir_files']} IR files)"
    )
    for label, r in shares.items():
        print(
            f"kernels run {label} (traced, B = 4096): {r['kernels']}, "
            f"{r['ns_per_flight_step']:.0f} ns per flight-step; the largest:"
        )
        for row in r["top"][:10]:
            mix = " ".join(f"{k}:{v}" for k, v in row["ops"].items())
            print(
                f"  {100 * row['share']:5.1f} %  {row['ns_per_flight_step']:6.1f} ns  "
                f"{row['kernel'][:34]:34s} {mix[:70]}"
            )
    if draws is not None:  # shares of the wall clock: both ran on the one device, as XLA runs them
        step = rows[4096]["ns_per_flight_step"]
        print(f"the gust draws alone, B = 4096 (the step: {step:.1f} ns per flight-step):")
        for name, r in draws.items():
            print(f"  {name:5s} {r['ns_per_flight_step']:5.1f} ns per flight-step, "
                  f"{100 * r['ns_per_flight_step'] / step:.0f} % of the step "
                  f"({r['cores_busy']:.2f} cores busy)")  # fmt: skip
    Path(a.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
