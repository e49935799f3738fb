"""The package's jit: its programs compile with the CPU options at top level, it works
inside other transformations, and an XLA that does not know an option compiles with its
defaults. Modules imported beside a compilation; a process's loops compiled whole."""

import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax._base import compiling
from quadjax.analysis.sampling import trajectory_keys
from quadjax.loop.closed_loop import rollout, rollout_jit
from quadjax.params import as_arrays


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the options are CPU's")
def test_a_flight_compiles_with_the_cpu_options():
    """The rollout compiled by the package's jit is XLA's program for those options, not
    its default one: the classic loop emitters fuse the step into other loops (counted in
    the compiled HLO; the module and argument names differ between the two functions)."""
    sc = quadjax.build(1, duration=0.1)
    p = as_arrays(sc.params)
    gk, _ = trajectory_keys(0, np.arange(3))

    def fusions(compiled):
        return compiled.as_text().count(" fusion(")

    ours = fusions(rollout_jit.lower(p, gk, sc.ref_fn, sc.config).compile())
    plain = jax.jit(lambda p, k: rollout(p, k, sc.ref_fn, sc.config)).lower(p, gk)
    assert ours == fusions(plain.compile(compiling.CPU_COMPILER_OPTIONS))
    assert ours != fusions(plain.compile())


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the options are CPU's")
def test_a_function_with_options_of_its_own_compiles_with_them():
    """``jit(f, options=QUICK_COMPILE_OPTIONS)`` is XLA's program for the package's options
    with those over them, not the package's own: LLVM at -O1 emits other machine code (the
    serialised executable's length). In float64 its flight is the default program's to
    rounding."""
    with jax.enable_x64(True):
        sc = quadjax.build(1, duration=0.1)
        p = as_arrays(sc.params)
        gk, _ = trajectory_keys(0, np.arange(3))

        def flight(p, k):  # one name for both programs: the module's name is in the bytes
            return rollout(p, k, sc.ref_fn, sc.config)

        quick = compiling.jit(flight, options=compiling.QUICK_COMPILE_OPTIONS)
        size = lambda c: len(c.runtime_executable().serialize())  # noqa: E731
        got = quick.lower(p, gk).compile()
        plain = jax.jit(flight).lower(p, gk)
        opts = compiling.CPU_COMPILER_OPTIONS
        assert size(got) == size(plain.compile({**opts, **compiling.QUICK_COMPILE_OPTIONS}))
        assert size(got) != size(plain.compile(opts))
        want = compiling.jit(flight)(p, gk)
        for a, b in zip(jax.tree_util.tree_leaves(got(p, gk)), jax.tree_util.tree_leaves(want),
                        strict=True):  # fmt: skip
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-11, atol=1e-12)


@pytest.mark.optimized  # the bits of the users' program (at -O0 the last bits move)
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the options are CPU's")
def test_the_whole_loop_options_take_copies_out_and_change_no_value(monkeypatch):
    """A large sweep's chunk compiles with WHOLE_LOOP_OPTIONS (copy insertion by region
    analysis): the compiled flight holds fewer copies than with the package's options
    alone, and its every output is the same to the bit. Only a process whose loops compile
    whole asks for them."""
    sc = quadjax.build(2, duration=0.2)
    p = as_arrays(sc.params)
    gk, _ = trajectory_keys(0, np.arange(64))  # a whole vector loop (sweep.LANES)

    def flight(p, k):
        return rollout(p, k, sc.ref_fn, sc.config)

    lowered = jax.jit(flight).lower(p, gk)
    opts = compiling.CPU_COMPILER_OPTIONS
    plain, region = (
        lowered.compile({**opts, **extra}) for extra in ({}, compiling.WHOLE_LOOP_OPTIONS)
    )
    assert region.as_text().count(" copy(") < plain.as_text().count(" copy(")
    for a, b in zip(jax.tree_util.tree_leaves(region(p, gk)), jax.tree_util.tree_leaves(plain(p, gk)),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    monkeypatch.setenv("XLA_FLAGS", compiling.WHOLE_LOOPS_FLAG)
    assert compiling.whole_loop_options() == compiling.WHOLE_LOOP_OPTIONS
    monkeypatch.setenv("XLA_FLAGS", "")
    assert compiling.whole_loop_options() is None


def test_inside_jit_grad_and_vmap_it_is_the_plain_function():
    f = compiling.jit(lambda x: jnp.sin(x) * x)
    x = jnp.linspace(0.1, 1.0, 5)
    want = jnp.sin(x) * x
    np.testing.assert_allclose(f(x), want, rtol=1e-6)
    np.testing.assert_allclose(jax.jit(f)(x), want, rtol=1e-6)
    np.testing.assert_allclose(jax.vmap(f)(x), want, rtol=1e-6)
    np.testing.assert_allclose(jax.grad(lambda x: f(x).sum())(x),
                               jnp.cos(x) * x + jnp.sin(x), rtol=1e-6)  # fmt: skip


def test_an_unknown_option_falls_back_to_xlas_defaults(monkeypatch):
    monkeypatch.setattr(compiling, "CPU_COMPILER_OPTIONS", {"xla_cpu_no_such_option": True})
    compiling._known.cache_clear()
    try:
        assert compiling.compiler_options() is None
        assert float(compiling.jit(lambda x: x + 1)(1.0)) == 2.0
    finally:
        compiling._known.cache_clear()


def test_every_jit_of_the_package_is_this_one():
    """No module of quadjax calls ``jax.jit`` itself: a program compiled beside this jit
    would miss its options (the rollout compiled in half the time with them)."""
    root = Path(quadjax.__file__).parent
    found = [
        f"{p.relative_to(root)}:{i}"
        for p in sorted(root.rglob("*.py"))
        if p.name != "compiling.py"
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if re.search(r"(?<![\w.])(jax\.jit\b|partial\(jax\.jit)", line.split("#")[0])
        and "``jax.jit``" not in line
    ]
    assert not found, found


def _module(folder: Path, name: str, body: str) -> str:
    (folder / f"{name}.py").write_text(body)
    return name


def test_compile_beside_imports_the_modules_beside_the_compilation(tmp_path, monkeypatch):
    """The program is the one ``compile()`` gives; the module was imported in the helper's
    own thread, and is loaded when the call returns (the thread is joined); a module that
    fails to import leaves the compilation alone and fails again where it is imported."""
    import sys

    monkeypatch.syspath_prepend(str(tmp_path))
    good = _module(tmp_path, "qj_prefetch_good",
                   "import threading\nTHREAD = threading.current_thread().name\n")  # fmt: skip
    bad = _module(tmp_path, "qj_prefetch_bad", "raise RuntimeError('no such backend')\n")
    lowered = jax.jit(lambda x: jnp.sin(x) * 2.0).lower(jnp.arange(3.0))
    compiled = compiling.compile_beside(lowered, compiling.importer(bad, good))
    assert good in sys.modules and sys.modules[good].THREAD == "quadjax-beside"
    assert bad not in sys.modules
    np.testing.assert_array_equal(compiled(jnp.arange(3.0)), lowered.compile()(jnp.arange(3.0)))
    with pytest.raises(RuntimeError, match="no such backend"):
        __import__(bad)
    for name in (good, bad):
        sys.modules.pop(name, None)


def test_a_task_beside_a_compilation_keeps_the_callers_float64_and_its_failure_is_its_own():
    """The task runs in float64 where the caller does (JAX keeps the setting per thread),
    and a task that raises leaves the compilation to return its program."""
    seen = []
    lowered = jax.jit(lambda x: x * 2.0).lower(1.0)
    with jax.enable_x64(True):
        compiling.compile_beside(lowered, lambda: seen.append(jnp.zeros(()).dtype))
    compiling.compile_beside(lowered, lambda: seen.append(jnp.zeros(()).dtype))
    outside = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
    assert seen == [jnp.float64, outside]

    def fails():
        raise RuntimeError("traced too soon")

    assert float(compiling.compile_beside(lowered, fails)(1.0)) == 2.0


def test_whole_loops_adds_its_flag_once_and_keeps_the_users_options(monkeypatch):
    """Before the backend starts the flag is added to XLA_FLAGS once, beside what was there;
    a user's own backend options are left alone; once the backend is up (as in this test
    session) nothing changes."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert not compiling.whole_loops()  # the suite's backend is up
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    monkeypatch.setattr(compiling, "backend_started", lambda: False)
    assert compiling.whole_loops() and compiling.whole_loops()
    flags = os.environ["XLA_FLAGS"].split()
    assert flags == ["--xla_force_host_platform_device_count=2", compiling.WHOLE_LOOPS_FLAG]
    assert compiling.whole_loops_active()
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_extra_options=a=1")
    assert not compiling.whole_loops() and not compiling.whole_loops_active()
    assert os.environ["XLA_FLAGS"] == "--xla_backend_extra_options=a=1"


def _in_a_fresh_process(script: str, mode: str) -> dict:
    """The JSON that ``script`` prints last, run with ``mode`` in a fresh float64 process
    with no XLA_FLAGS of this session's."""
    import json
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_ENABLE_X64"] = "1"
    out = subprocess.run([sys.executable, "-c", script, mode], env=env, capture_output=True,
                         text=True, timeout=300, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


_SWEEP_IN_A_FRESH_PROCESS = """
import json, sys
from quadjax._base import compiling
active = compiling.whole_loops() if sys.argv[1] == "on" else False
import jax, numpy as np, quadjax
from quadjax.analysis.sweep import SweepSpec, run_sweep
sc = quadjax.build(2, duration=0.3)
r = run_sweep(sc, SweepSpec(8, 0.4))
from quadjax.analysis.sampling import trajectory_keys, sample_factors
from quadjax.analysis.sweep import batch_rollout
keys, _ = trajectory_keys(0, np.arange(64))
f = np.asarray(sample_factors(0, np.arange(64), 0.4), np.float64)
hlo = batch_rollout.lower(sc.params, keys, f, sc.ref_fn, sc.config.replace(record_every=0)).compile().as_text()
print(json.dumps({"active": active, "summary_says": r.summary["performance"]["whole_loops"],
                  "whole": hlo.count("xla_cpu_small_call"), "table": np.asarray(r.table).tolist()}))
"""


def test_a_sweep_with_its_loops_compiled_whole_flies_the_same_flights():
    """In float64, the sweep of a process that compiles its loops whole (XLA's small-loop
    hoisting) equals that of one that does not, to rounding: the same computation in
    another code layout. Its summary says how it was compiled."""

    on, off = (_in_a_fresh_process(_SWEEP_IN_A_FRESH_PROCESS, m) for m in ("on", "off"))
    assert on["active"] and on["summary_says"] and not off["summary_says"]
    assert on["whole"] >= 1 and off["whole"] == 0  # the steps' loop is one function
    a, b = np.asarray(on["table"]), np.asarray(off["table"])
    assert np.all(np.isfinite(a)) and a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


_GRADIENT_IN_A_FRESH_PROCESS = r"""
import json, sys
from quadjax._base import compiling
flights = 8
if sys.argv[1] == "on":
    assert compiling.whole_loops(compiling.step_loops_flag(flights, itemsize=8))
import jax, jax.numpy as jnp, numpy as np, quadjax
from quadjax._base import layout
from quadjax.analysis.tuning.loss import LossWeights, flight_costs, training_config
sc = quadjax.build(2, duration=0.3)
config = training_config(sc.config)
keys = jax.random.split(jax.random.key(0), flights)
factors = jnp.asarray(np.random.default_rng(0).uniform(0.6, 1.4, (flights, 4)))
lg = {k: jnp.log(layout.broadcast(getattr(sc.params.gains, k), (flights,)))
      for k in ("c1", "c2", "gamma")}
def grad(lg):
    costs = flight_costs(lg, sc.params, keys, factors, ref_fn=sc.ref_fn, config=config,
                         weights=LossWeights())[0]
    return jnp.sum(costs)
compiled = compiling.jit(jax.grad(grad)).lower(lg).compile()
hlo = compiled.as_text()
g = compiled(lg)
import re
trips = []  # the trip counts of the loops compiled whole (each in its own computation)
for name in re.findall(r"to_apply=%([\w.\-]+)[^\n]*xla_cpu_small_call", hlo):
    body = hlo.split("%" + name + " ", 1)[1].split("\n}", 1)[0]
    trips += [int(n) for n in re.findall(r'known_trip_count":\{"n":"(\d+)"', body)]
blocks = len(re.findall(r'known_trip_count":\{"n":"3"', hlo))  # the loops of 3 blocks
print(json.dumps({"trips": trips, "blocks": blocks,
                  "grad": {k: np.asarray(v).tolist() for k, v in g.items()}}))
"""


def test_a_gradient_with_its_loops_of_steps_compiled_whole_is_the_same():
    """In float64, a tuning gradient compiled with the tuning command's flag
    (``step_loops_flag``) takes its loops of steps whole (the forward, the forward with
    its residuals, the backward) and leaves the backward's loop of blocks a loop; its
    gradient equals that of a process without the flag, to rounding."""

    on, off = (_in_a_fresh_process(_GRADIENT_IN_A_FRESH_PROCESS, m) for m in ("on", "off"))
    # the loops of 100 steps compiled whole; of the loops of 3 blocks, the forward's may be
    # too (a sweep's are), but not the backward's, which holds two loops of steps
    assert on["trips"].count(100) >= 3 and set(on["trips"]) <= {3, 100} and off["trips"] == []
    assert on["trips"].count(3) < on["blocks"] == off["blocks"]
    for k, g in off["grad"].items():
        g, h = np.asarray(g), np.asarray(on["grad"][k])
        assert np.all(np.isfinite(g)) and np.any(g != 0)
        np.testing.assert_allclose(h, g, rtol=1e-9, atol=1e-12)


def test_then_runs_in_the_callers_thread_after_the_compilation_while_the_task_may_run():
    """``Beside(task, then)``: ``then`` runs in the calling thread once the program has
    compiled, while the task (in its thread) is still going; the call returns only when the
    task has ended, and a ``then`` that raises leaves the program to be returned."""
    import threading

    events, release = [], threading.Event()

    class Lowered:  # a compilation that records when it ends
        def compile(self):
            events.append(("compiled", threading.current_thread().name))
            return "program"

    def task():
        release.wait(10)  # held until `then` has run: the two overlap
        events.append(("task", threading.current_thread().name))

    def then():
        events.append(("then", threading.current_thread().name))
        release.set()

    main = threading.current_thread().name
    beside = compiling.Beside(task, then)
    assert compiling.compile_beside(Lowered(), beside) == "program"
    assert events == [("compiled", main), ("then", main), ("task", "quadjax-beside")]

    def fails():
        raise RuntimeError("no figures here")

    assert compiling.compile_beside(Lowered(), compiling.Beside(None, fails)) == "program"
