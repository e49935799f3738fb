"""Sweep throughput (trajectory-steps per second) against batch size, scenarios 1 and 2,
float32 and float64, compile time apart from steady state; the speed goals measured side
by side with the scalar C loop (``c_reference.py``, run before and after them on every
core, with the spread of its two runs); the README's sweep command end to end (``quadjax
sweep --scenario 2 --seeds 1000 --inertia-spread 0.4 --duration 60`` in a fresh process,
start-up, compilation, envelope and figures included) against the C loop's time for the
same 60 M steps; the fixed cost per step and the cost per flight-step; a tuning step's
cost per flight-step against a forward sweep's, and the tuning command's wall time from an
empty cache; a million 1 s flights (``quadjax sweep --seeds 1000000 --duration 1``: wall,
rate, peak memory, bytes written) against the 4096 x 10 s sweep's steady rate; a
worst-case search's cost per added budget flight against a flight of that sweep;
``--processes 2`` against one process; the NumPy baseline; and a GPU row where JAX finds a
GPU.

    python benchmarks/throughput.py            # full table (about 15 minutes on 2 cores)
    python benchmarks/throughput.py --quick    # small sizes

Writes ``benchmarks/results/throughput_<full|quick>.json`` and ``.png``. Every CPU core is
exposed as a JAX device (as the CLI does) unless XLA_FLAGS is set. The goal rows run as
the sweep command runs sweeps that large: its default chunk, and its loops of steps
compiled whole (``quadjax._base.compiling.whole_loops``, from ``cli.WHOLE_LOOPS_MIN_FLIGHT_STEPS``);
the per-batch rows and the tuning step's 64-flight forward as the library and a sweep that
small compile them; the tuning step is the tuning command's, run in its own process as a
user runs it. The tuning step is also set against the same forward compiled whole.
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

import numpy as np

HERE = Path(__file__).parent
RESULTS = HERE / "results"


def _goal_rows(goal_batch, goal_duration):
    """The goal measurements: a ``goal_batch``-seed sweep (spread 0.4) of each scenario, as
    the sweep command runs it (its default chunk; the process compiles its loops whole,
    ``quadjax._base.compiling.whole_loops``, set by the parent)."""
    import quadjax
    from quadjax.analysis.sweep import SweepSpec, run_sweep

    rows = []
    for scenario in (1, 2):
        r = run_sweep(quadjax.build(scenario, duration=goal_duration), SweepSpec(goal_batch, 0.4))
        p = r.summary["performance"]
        rows.append({"scenario": scenario, "batch": goal_batch, "duration": goal_duration,
                     "traj_steps_per_s": p["traj_steps_per_s"], "compile_s": p["compile_s"],
                     "chunk": p["chunk"], "whole_loops": p["whole_loops"]})  # fmt: skip
        print(f"  goal row, scenario {scenario}, {goal_batch} x {goal_duration:g} s: "
              f"{p['traj_steps_per_s'] / 1e6:.2f} M traj-steps/s, compile {p['compile_s']:.1f} s "
              f"(chunk {p['chunk']}, loops compiled whole: {p['whole_loops']})", flush=True)  # fmt: skip
    return rows


def _forward_s(batch, duration, repeats=3):
    """Seconds of one ``batch``-flight forward sweep of scenario 2 (steady state, the best
    of ``repeats`` after the compiling one), in this process's compilation."""
    import quadjax
    from quadjax.analysis.sweep import SweepSpec, run_sweep

    sc = quadjax.build(2, duration=duration)
    rates = [run_sweep(sc, SweepSpec(batch, 0.4)).summary["performance"]["traj_steps_per_s"]
             for _ in range(repeats + 1)][1:]  # fmt: skip
    return batch * round(duration / 1e-3) / max(rates)


def _fresh_user():
    """A temporary folder and the environment of a user who runs a command there for the
    first time: this session's XLA_FLAGS and cache settings left out, a fresh user cache
    folder (the CLI keeps its compilation cache there, ``quadjax.app.cli.runtime.compilation_cache``)."""
    import tempfile

    tmp = Path(tempfile.mkdtemp())
    drop = ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR", "QUADJAX_CACHE")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env["XDG_CACHE_HOME"] = str(tmp / "cache")
    return tmp, env


def _end_to_end(seeds, duration):
    """The README's sweep command as a user runs it, in a fresh process (Python and JAX
    start-up, compilation, the envelope and the figures included): its wall time with a
    cold compilation cache (a fresh user cache folder), then run again with the cache the
    first run left (the CLI keeps it, ``quadjax.app.cli.runtime.compilation_cache``)."""
    tmp, env = _fresh_user()
    runs = []
    for label in ("cold", "warm"):
        out = tmp / f"sweep-{label}"
        cmd = [sys.executable, "-m", "quadjax", "sweep", "--scenario", "2", "--seeds", str(seeds),
               "--inertia-spread", "0.4", "--duration", str(duration), "--out", str(out)]  # fmt: skip
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        perf = json.loads((out / "summary.json").read_text())["performance"]
        runs.append({"cache": label, "wall_s": wall, "compile_s": perf["compile_s"],
                     "traj_steps_per_s": perf["traj_steps_per_s"]})  # fmt: skip
        print(f"  `quadjax {' '.join(cmd[3:-2])}`, {label} cache: {wall:.1f} s wall (compile "
              f"{perf['compile_s']:.1f} s, {perf['traj_steps_per_s'] / 1e6:.2f} M traj-steps/s "
              "steady)", flush=True)  # fmt: skip
    return {"command": " ".join(["quadjax"] + cmd[3:-2]), "wall_s": runs[0]["wall_s"],
            "warm_wall_s": runs[1]["wall_s"], "compile_s": runs[0]["compile_s"],
            "traj_steps_per_s": runs[0]["traj_steps_per_s"], "runs": runs,
            "steps": seeds * round(duration / 1e-3)}  # fmt: skip


def _peak_run(cmd, env) -> tuple:
    """Run ``cmd`` to its end: (wall seconds, the peak resident memory of its process [B])
    read by a parent of its own, so that no other child's peak counts."""
    probe = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, "
             "capture_output=True); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")  # fmt: skip
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", probe, *cmd], env=env, check=True,
                         capture_output=True, text=True)  # fmt: skip
    return time.perf_counter() - t0, int(out.stdout.split()[-1]) * 1024


def _bytes_under(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _short_flights(seeds: int):
    """Many short flights, as the sweep command runs them in a fresh process (its own
    compilation cache, warmed by a first run): ``quadjax sweep --scenario 2 --seeds SEEDS
    --inertia-spread 0.4 --duration 1``, its wall time, flight-steps per second of that
    wall, peak resident memory and bytes written (docs/performance.md#segments)."""
    tmp, env = _fresh_user()
    runs = []
    for label in ("warm-up", "measured"):
        out = tmp / f"short-{label}"
        cmd = [sys.executable, "-m", "quadjax", "sweep", "--scenario", "2", "--seeds", str(seeds),
               "--inertia-spread", "0.4", "--duration", "1", "--out", str(out)]  # fmt: skip
        wall, peak = _peak_run(cmd, env)
        perf = json.loads((out / "summary.json").read_text())["performance"]
        runs.append({"wall_s": wall, "peak_rss_bytes": peak, "bytes_written": _bytes_under(out),
                     "files": sum(1 for _ in out.rglob("*")), "compile_s": perf["compile_s"],
                     "steady_traj_steps_per_s": perf["traj_steps_per_s"]})  # fmt: skip
    row = dict(runs[-1], command=" ".join(["quadjax"] + cmd[3:-2]), steps=seeds * 1000,
               traj_steps_per_s=seeds * 1000 / runs[-1]["wall_s"])  # fmt: skip
    print(f"  `{row['command']}`: {row['wall_s']:.1f} s wall, {row['traj_steps_per_s'] / 1e6:.2f} "
          f"M flight-steps/s of it, {row['peak_rss_bytes'] / 2**30:.2f} GiB peak, "
          f"{row['bytes_written'] / 2**20:.0f} MiB in {row['files']} files", flush=True)  # fmt: skip
    return row


def _worst_case_row(budgets=(320, 640), duration=10.0, repeats=2):
    """A worst-case search's steady cost per budget flight: ``quadjax worst-case --scenario 2
    --duration 10 --budget B`` for the two budgets, each run ``repeats`` times in fresh
    processes on one compilation cache (the first run of each warms it), the best of its
    wall time less its first step's (worst.json's ``wall_s - compile_s``); the difference
    over the budgets' difference."""
    tmp, env = _fresh_user()
    best = {}
    for r in range(repeats + 1):
        for b in budgets:
            out = tmp / f"worst-{b}-{r}"
            cmd = [sys.executable, "-m", "quadjax", "worst-case", "--scenario", "2", "--duration",
                   str(duration), "--budget", str(b), "--out", str(out)]  # fmt: skip
            subprocess.run(cmd, env=env, check=True, capture_output=True)
            w = json.loads((out / "worst.json").read_text())
            if r:
                best[b] = min(best.get(b, np.inf), w["wall_s"] - w["compile_s"])
    lo, hi = budgets
    per_flight = (best[hi] - best[lo]) / (hi - lo)
    print(f"  worst-case search, {duration:g} s flights: {best[lo]:.1f} s at budget {lo}, "
          f"{best[hi]:.1f} s at {hi} (its first step excluded): {per_flight * 1e3:.1f} ms per "
          "added budget flight", flush=True)  # fmt: skip
    return {"command": f"quadjax worst-case --scenario 2 --duration {duration:g} --budget B",
            "budgets": list(budgets), "steady_s": [best[lo], best[hi]],
            "s_per_budget_flight": per_flight, "duration": duration}  # fmt: skip


def _gradient_row(batch, duration):
    """A tuning step's cost per flight-step against a forward sweep's, same flights: the
    tuning command as a user runs it (``quadjax tune --scenario 2 --steps 4``, adam), in a
    fresh process with a cold compilation cache, its steps' mean from its summary; the
    forward in this process."""
    tmp, env = _fresh_user()
    cmd = [sys.executable, "-m", "quadjax", "tune", "--scenario", "2", "--steps", "4", "--batch",
           str(batch), "--duration", str(duration), "--out", str(tmp / "tune")]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    r = json.loads((tmp / "tune" / "summary.json").read_text())
    fwd = _forward_s(batch, duration)
    row = {"command": " ".join(["quadjax"] + cmd[3:-2]), "batch": batch, "duration": duration,
           "tune_step_s": r["step_s"], "tune_first_step_s": r["compile_s"],
           "tune_traced_s": r["traced_s"], "quick_compile": r["quick_compile"],
           "command_wall_s": wall, "forward_s": fwd, "gradient_vs_forward": r["step_s"] / fwd}  # fmt: skip
    ahead = (
        ""
        if r["traced_s"] is None
        else f", its program made beside the validation in {r['traced_s']:.1f} s"
    )
    print(f"  `{row['command']}`: steps of {r['step_s']:.2f} s (the first {r['compile_s']:.1f} s"
          f"{ahead}; the command {wall:.1f} s) against {fwd:.2f} s forward: "
          f"{row['gradient_vs_forward']:.1f} x per flight-step", flush=True)  # fmt: skip
    return row


def _costs(rows, scenario, dtype_name):
    """Fixed cost per step (the step time at the smallest batch) and cost per flight-step
    (the slope between the two largest batches), from the batch rows."""
    rs = sorted((r for r in rows if r["scenario"] == scenario and r["dtype"] == dtype_name),
                key=lambda r: r["batch"])  # fmt: skip
    step = [r["batch"] / r["traj_steps_per_s"] for r in rs]  # s per step
    slope = (step[-1] - step[-2]) / (rs[-1]["batch"] - rs[-2]["batch"])
    return {"fixed_us_per_step": 1e6 * step[0], "batch_fixed": rs[0]["batch"],
            "ns_per_flight_step": 1e9 * slope,
            "batches_slope": [rs[-2]["batch"], rs[-1]["batch"]]}  # fmt: skip


def _measure(dtype_name, batches, scenarios, duration):
    import jax

    import quadjax
    from quadjax.analysis.sweep import SweepSpec, run_sweep

    rows = []
    for scenario in scenarios:
        sc = quadjax.build(scenario, duration=duration)
        for b in batches:
            r = run_sweep(sc, SweepSpec(2 * b, 0.4), chunk=b)
            p = r.summary["performance"]
            rows.append({"scenario": scenario, "dtype": dtype_name, "batch": b,
                         "traj_steps_per_s": p["traj_steps_per_s"], "compile_s": p["compile_s"],
                         "diverged": r.summary["diverged"]})  # fmt: skip
            print(f"  scenario {scenario} {dtype_name} batch {b:5d}: "
                  f"{p['traj_steps_per_s'] / 1e6:6.2f} M traj-steps/s, compile {p['compile_s']:.1f} s",
                  flush=True)  # fmt: skip
    return {"rows": rows, "devices": [str(d) for d in jax.local_devices()],
            "jax_version": jax.__version__, "backend": jax.default_backend()}  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return _child_main(a)
    env = dict(os.environ)
    if "xla_force_host_platform_device_count" not in env.get("XLA_FLAGS", ""):
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count()}"
        ).strip()
    results = {"machine": _cpu_name(),
               "cpu_count": os.cpu_count(), "python": platform.python_version(), "runs": {}}  # fmt: skip
    sys.path.insert(0, str(HERE))

    def child(name, child_env):
        proc = subprocess.run([sys.executable, __file__, "--child", name] + (["--quick"] if a.quick else []),
                              env=child_env, capture_output=True, text=True, check=True)  # fmt: skip
        for line in proc.stdout.splitlines():
            if line.startswith("RESULT "):
                return json.loads(line[7:])
            print(line)
        return None

    goal_forward_s = _goals(a, env, child, results)
    _dtypes(env, child, results, goal_forward_s)
    results["processes"] = _processes_row(a.quick)
    gpu = _gpu_env()
    results["gpu"] = child("float32", gpu) if gpu else "no GPU on this machine: no GPU row"
    if not gpu:
        print("  no GPU on this machine: no GPU row")
    results["numpy_baseline_traj_steps_per_s"] = _numpy_rate()
    RESULTS.mkdir(exist_ok=True)
    tag = "quick" if a.quick else "full"
    path = RESULTS / f"throughput_{tag}.json"
    path.write_text(json.dumps(results, indent=2) + "\n")
    _plot(results, RESULTS / f"throughput_{tag}.png")
    print(f"wrote {path}")


def _child_main(a):
    """A child process's measurement, printed as one RESULT line of JSON."""
    batches = [64, 256] if a.quick else [64, 256, 1024, 4096, 8192]
    duration = 0.5 if a.quick else 2.0
    goal_batch, goal_duration = (256, 0.5) if a.quick else (4096, 10.0)
    if a.child == "goal":
        rows = _goal_rows(goal_batch, goal_duration)
        fwd = _forward_s(*((16, 1.0) if a.quick else (64, 10.0)))
        print("RESULT " + json.dumps({"rows": rows, "gradient_forward_s": fwd}))
        return
    if a.child == "e2e":
        seeds, dur = (64, 2.0) if a.quick else (1000, 60.0)
        out = _end_to_end(seeds, dur)
        out["short_flights"] = _short_flights(20_000 if a.quick else 1_000_000)
        out["worst_case"] = _worst_case_row(*(((176, 272), 1.0, 1) if a.quick else ()))
        print("RESULT " + json.dumps(out))
        return
    out = _measure(a.child, batches, (1, 2), duration)
    if a.child == "float32":
        out["gradient"] = _gradient_row(*((16, 1.0) if a.quick else (64, 10.0)))
    print("RESULT " + json.dumps(out))


def _goals(a, env, child, results) -> float:
    """The goals: the scalar C loop on every core, then the sweeps and the README's sweep
    command end to end, then the C loop again; returns the forward's seconds that the
    tuning step is compared with."""
    import c_reference

    exe = c_reference.build()
    c_flights, c_steps = (64, 2000) if a.quick else (256, 10_000)
    c_runs = [c_reference.run(exe, c_flights, c_steps)] if exe else []
    print("goal rows (float32):", flush=True)
    from quadjax._base.compiling import WHOLE_LOOPS_FLAG

    # the sweep command's own compilation: its loops of steps compiled whole (cli)
    goal_env = dict(env, JAX_ENABLE_X64="0", XLA_FLAGS=f"{env['XLA_FLAGS']} {WHOLE_LOOPS_FLAG}")
    goal_out = child("goal", goal_env)
    goal = goal_out["rows"]
    print("the README's sweep command, end to end:", flush=True)
    e2e = child("e2e", dict(env, JAX_ENABLE_X64="0"))
    if exe:
        c_runs.append(c_reference.run(exe, c_flights, c_steps))
    c_rate = sum(r["traj_steps_per_s"] for r in c_runs) / len(c_runs) if c_runs else None
    rates = [r["traj_steps_per_s"] for r in c_runs]
    results["c_loop"] = {"runs": c_runs, "mean_traj_steps_per_s": c_rate,
                         "spread_max_over_min": max(rates) / min(rates) if rates else None}  # fmt: skip
    results["goal"] = goal
    if c_rate:
        print(f"  scalar C loop before / after: {rates[0] / 1e6:.2f} / {rates[-1] / 1e6:.2f} M "
              f"traj-steps/s (spread {results['c_loop']['spread_max_over_min']:.2f} x)")  # fmt: skip
        print(
            f"  scalar C loop ({len(c_runs)} runs around them): {c_rate / 1e6:.2f} M traj-steps/s"
        )
        for row in goal:
            row["vs_c_loop"] = row["traj_steps_per_s"] / c_rate
            print(f"  scenario {row['scenario']}: {row['vs_c_loop']:.2f} x the C loop")
    s1, s2 = (r["traj_steps_per_s"] for r in goal)
    results["scenario2_cost_per_step_vs_scenario1"] = s1 / s2
    print(f"  scenario 2 costs {s1 / s2:.2f} x scenario 1 per step")
    if e2e and c_rate:
        c_time = e2e["steps"] / c_rate
        e2e["c_loop_s"] = c_time
        e2e["vs_c_loop_time"] = e2e["wall_s"] / c_time
        e2e["vs_c_loop_time_warm"] = e2e["warm_wall_s"] / c_time
        print(f"  end to end: {e2e['wall_s']:.1f} s cold, {e2e['warm_wall_s']:.1f} s warm, "
              f"against {c_time:.1f} s for the C loop's {e2e['steps'] / 1e6:.1f} M steps "
              f"({e2e['vs_c_loop_time']:.2f} / {e2e['vs_c_loop_time_warm']:.2f} of its time)")  # fmt: skip
    if e2e:
        short, worst = e2e.pop("short_flights"), e2e.pop("worst_case")
        s2 = next(r for r in goal if r["scenario"] == 2)
        short["vs_long_sweep"] = short["traj_steps_per_s"] / s2["traj_steps_per_s"]
        flight_s = s2["duration"] / 1e-3 / s2["traj_steps_per_s"]  # a long sweep's flight
        worst["vs_sweep_flight"] = worst["s_per_budget_flight"] / (
            worst["duration"] / s2["duration"] * flight_s
        )
        print(f"  short flights: {short['vs_long_sweep']:.2f} of the {s2['batch']} x "
              f"{s2['duration']:g} s sweep's steady rate; worst-case: "
              f"{worst['vs_sweep_flight']:.1f} x a flight of that sweep", flush=True)  # fmt: skip
        results["short_flights"], results["worst_case"] = short, worst
    results["end_to_end"] = e2e
    return goal_out["gradient_forward_s"]


def _dtypes(env, child, results, goal_forward_s: float):
    """Each dtype's rows and costs, and the tuning step against the forward compiled whole."""
    for dtype_name, x64 in (("float32", "0"), ("float64", "1")):
        print(f"{dtype_name}:", flush=True)
        run = results["runs"][dtype_name] = child(dtype_name, dict(env, JAX_ENABLE_X64=x64))
        run["costs"] = {s: _costs(run["rows"], s, dtype_name) for s in (1, 2)}
        for s, c in run["costs"].items():
            print(f"  scenario {s} {dtype_name}: fixed {c['fixed_us_per_step']:.0f} us per step "
                  f"(B = {c['batch_fixed']}), {c['ns_per_flight_step']:.0f} ns per flight-step "
                  f"(slope over B = {c['batches_slope']})")  # fmt: skip
    grad = results["runs"]["float32"]["gradient"]
    # against the forward compiled whole, as the sweep command compiles large sweeps (a
    # 64-flight one it compiles as the library does, cli.runtime.WHOLE_LOOPS_MIN_FLIGHT_STEPS)
    grad["whole_loops_forward_s"] = goal_forward_s
    grad["gradient_vs_whole_loops_forward"] = grad["tune_step_s"] / grad["whole_loops_forward_s"]
    print(f"  tuning step against the same forward compiled whole "
          f"({grad['whole_loops_forward_s']:.2f} s): {grad['gradient_vs_whole_loops_forward']:.1f} x")  # fmt: skip


def _numpy_rate() -> float:
    """The NumPy baseline's flight-steps per second (batch 1024, float64)."""
    from numpy_baseline import rollout_numpy

    rollout_numpy(5, batch=1024)
    t0 = time.perf_counter()
    rollout_numpy(300, batch=1024)
    rate = 1024 * 300 / (time.perf_counter() - t0)
    print(f"numpy baseline (batch 1024, float64): {rate / 1e6:.3f} M traj-steps/s")
    return rate


def _processes_row(quick):
    """A scenario-2 sweep as ``--processes 2`` (1 device each) against 1 process x 2 devices:
    steady-state rates from their summary.json."""
    import tempfile

    n, duration = (256, 0.5) if quick else (2048, 5.0)
    row = {}
    for procs in (1, 2):
        out = Path(tempfile.mkdtemp()) / "sweep"
        cmd = [sys.executable, "-m", "quadjax", "sweep", "--seeds", str(n), "--duration",
               str(duration), "--envelope", "0", "--processes", str(procs), "--out", str(out)]  # fmt: skip
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        perf = json.loads((out / "summary.json").read_text())["performance"]
        row[f"{procs}_process"] = {"traj_steps_per_s": perf["traj_steps_per_s"], "wall_s": wall,
                                   "compile_s": perf["compile_s"]}  # fmt: skip
        print(f"  {procs} process(es), {n} x {duration:g} s: {perf['traj_steps_per_s'] / 1e6:.2f} M "
              f"traj-steps/s steady, {wall:.1f} s wall with start-up", flush=True)  # fmt: skip
    return row


def _cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{platform.machine()} {line.split(':', 1)[1].strip()}"
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}".strip()


def _gpu_env():
    """The environment of a GPU child run, or None when JAX finds no GPU."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    probe = subprocess.run([sys.executable, "-c", "import jax; print(jax.default_backend())"],
                           env=env, capture_output=True, text=True)  # fmt: skip
    return env if probe.stdout.strip() == "gpu" else None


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
    if results.get("c_loop", {}).get("mean_traj_steps_per_s"):
        ax.axhline(results["c_loop"]["mean_traj_steps_per_s"] / 1e6, color="r", ls=":",
                   label="scalar C loop, every core")  # fmt: skip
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
