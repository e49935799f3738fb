"""How the package's programs compile: every jitted function of quadjax goes through
:func:`jit`, which compiles it with :data:`CPU_COMPILER_OPTIONS` on a CPU backend.

The options are given per compilation (``jax.jit``'s ``compiler_options``), not in
``XLA_FLAGS``, so they reach the programs of a notebook as well as the command line's,
and leave other code in the process alone. They are read when a function is first
called, once JAX's backend is known, and left out where the installed XLA does not know
them (a newer XLA that has retired an option compiles with its defaults, not an error).
The persistent compilation cache keys on them, so programs compiled with and without
them never mix.

One more option cannot be given per compilation, only to the whole process before JAX's
backend starts (:func:`whole_loops`): XLA's CPU runtime compiles a small loop as one
function instead of dispatching its body's kernels one by one. The sweep commands turn
it on for large sweeps, every loop below a large threshold (:data:`WHOLE_LOOPS_FLAG`),
and the tuning command for its gradient's loops of steps alone, a threshold sized for its
flights (:func:`step_loops_flag`; :mod:`quadjax.app.cli`); a notebook can too.

A function may add options of its own (``jit(f, options=...)``): the tuning step of a
short run compiles with :data:`QUICK_COMPILE_OPTIONS`, LLVM's cheaper optimisation, since
it runs too little for the faster code to pay back the compilation
(:func:`quick_compile_pays`), and a large sweep's chunk with :data:`WHOLE_LOOP_OPTIONS`
(:func:`whole_loop_options`), a finer copy analysis that takes most of the copies out of
its steps' loop.
"""

from __future__ import annotations

import functools
import importlib
import os
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import jax

#: XLA options for quadjax's programs on CPU.
#:
#: - ``xla_cpu_use_fusion_emitters = False``: XLA's classic loop emitters instead of the
#:   newer fusion emitters. Measured on this batch-last step: sweeps run 10-25 % faster,
#:   and a flight's program compiles in a half to two thirds of the time (a scenario-2
#:   rollout 3.2 s against 6.8 s, a 60 s flight 4.4 s against 6.4 s), a tuning gradient
#:   in 7.3-7.7 s against 8.8 s, with the same run times (docs/performance.md#one-jit).
#: - ``xla_cpu_prefer_vector_width = 512``: 512-bit vectors where the CPU has them
#:   (AVX-512; XLA's default prefers 256), another 1.3x; without AVX-512 it does nothing.
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_cpu_prefer_vector_width": 512}


#: Options for a program that runs little after it compiles: LLVM at -O1 instead of -O3
#: (no loop vectoriser). Measured on the tuning gradient (2 cores,
#: docs/performance.md#quick-compile): it compiles about a second sooner and its steps run 8 % slower. A sweep's
#: chunk gains nothing from it (it compiled 0.3 s faster and ran 2.6x slower), so only the
#: tuning step takes it, and only for a short run (:func:`quick_compile_pays`).
QUICK_COMPILE_OPTIONS = {"xla_backend_optimization_level": 1}


def quick_compile_options() -> dict | None:
    """:data:`QUICK_COMPILE_OPTIONS` as a ``jit``'s ``options``, or None where the process
    compiles with most of XLA's optimisations off already (``JAX_DISABLE_MOST_OPTIMIZATIONS``,
    as the test suite does), which -O1 would raise."""
    return None if jax.config.read("jax_disable_most_optimizations") else QUICK_COMPILE_OPTIONS


#: The gradient flight-steps of a run (steps x flights x steps a flight) below which the
#: tuning step takes :data:`QUICK_COMPILE_OPTIONS`: smoke runs and tests, whose compilation
#: is most of their time. Above it the step's own cost rules: it is what every step of a
#: run pays, and the tuning goal is a step of at most 6 forward steps at 64 flights with
#: a first step of at most 10 s. Measured on the CLI's run of 4 x 64 x 10 s (2 cores, three
#: alternated pairs, cold caches, docs/performance.md#quick-compile): steps of 0.75-0.80 s at
#: -O3 against 0.82-0.87 s at -O1 (8 % dearer), a first step of 8.8-9.0 s against 7.6-8.4 s.
#: In wall time alone -O1 would break even near 15 M flight-steps; up to that a run pays at
#: most a second more for the cheaper steps.
QUICK_COMPILE_MAX_FLIGHT_STEPS = 1_000_000

#: ... and where the process compiles the gradient's loops of steps whole (the tuning
#: command, :func:`step_loops_flag`). Whole, those loops are three large functions for
#: LLVM, and -O3 costs more: measured on the CLI's run of 4 x 64 x 10 s (2 cores, cold
#: caches), steps of 0.37 s at -O3 against 0.40 s at -O1, 3.7 s more compilation. -O1
#: breaks even near 80 M flight-steps.
QUICK_COMPILE_MAX_FLIGHT_STEPS_WHOLE = 64_000_000


def quick_compile_pays(flight_steps: int) -> bool:
    """Whether a run of ``flight_steps`` gradient flight-steps in all is short enough for
    :data:`QUICK_COMPILE_OPTIONS` (the tuning command: ``steps x batch x`` steps a flight):
    below :data:`QUICK_COMPILE_MAX_FLIGHT_STEPS`, or
    :data:`QUICK_COMPILE_MAX_FLIGHT_STEPS_WHOLE` where this process compiles small loops
    whole (:func:`loops_whole`)."""
    limit = (
        QUICK_COMPILE_MAX_FLIGHT_STEPS_WHOLE if loops_whole() else QUICK_COMPILE_MAX_FLIGHT_STEPS
    )
    return flight_steps < limit


@functools.cache
def _known(backend: str, options: frozenset) -> bool:
    """Whether the XLA of ``backend`` (the default one) accepts ``options`` (one tiny
    compile)."""
    try:
        jax.jit(lambda x: x + 1).lower(1.0).compile(dict(options))
    except Exception:  # noqa: BLE001 - an XLA that renamed or dropped an option
        return False
    return True


def compiler_options(extra: dict | None = None) -> dict | None:
    """The options for the default backend's compilations: :data:`CPU_COMPILER_OPTIONS`,
    with ``extra`` over them, on a CPU whose XLA knows them all, else None (XLA's
    defaults)."""
    backend = jax.default_backend()
    options = {**CPU_COMPILER_OPTIONS, **(extra or {})}
    if backend == "cpu" and _known(backend, frozenset(options.items())):
        return options
    return None


def _top_level() -> bool:
    """Whether a call happens outside every JAX transformation: JAX takes compiler options
    only on a jitted function called there, the outer program's options govern one called
    inside another's trace (``jit``, ``grad``, ``vmap``). Where this JAX cannot tell, no."""
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # pragma: no cover - a JAX that moved it
        return False
    return trace_state_clean()


class _Jit:
    """``jax.jit(fun, compiler_options=compiler_options(options), **kwargs)``, made at the
    first use, when the backend is known (``options`` may be a function, called then);
    called inside another function's trace, the same
    ``jax.jit(fun, **kwargs)`` without options. It is that jitted function in every other
    respect (``lower``, ``trace``, ``eval_shape``, ``clear_cache`` ...)."""

    def __init__(self, fun, kwargs, options=None):
        functools.update_wrapper(self, fun)
        self._fun, self._kwargs, self._jitted, self._nested = fun, kwargs, None, None
        self._options: Any = options

    def _get(self):
        if self._jitted is None:
            options = self._options() if callable(self._options) else self._options
            self._jitted = jax.jit(self._fun, compiler_options=compiler_options(options),  # pyright: ignore[reportArgumentType]
                                   **self._kwargs)  # fmt: skip
        return self._jitted

    def __call__(self, *args, **kwargs):
        if _top_level():
            return self._get()(*args, **kwargs)
        if self._nested is None:
            self._nested = jax.jit(self._fun, **self._kwargs)
        return self._nested(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_fun", "_kwargs", "_jitted", "_nested", "_options"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun=None, *, options=None, **kwargs) -> Any:
    """``jax.jit`` with the package's compiler options: ``jit(f, static_argnames=...)``, or
    as a decorator, ``@jit`` and ``@jit(static_argnames=...)``. ``options``: XLA options
    over :data:`CPU_COMPILER_OPTIONS` for this function (on CPU, as those are), such as
    :data:`QUICK_COMPILE_OPTIONS`, or a function that gives them (or None) at the first
    call, such as :func:`whole_loop_options`."""
    if fun is None:
        return lambda f: _Jit(f, kwargs, options)
    return _Jit(fun, kwargs, options)


class Beside(NamedTuple):
    """Work around a compilation (:func:`compile_beside`): ``task`` in a thread while it
    compiles, and ``then`` in the caller's thread once it has, while that thread may still
    run (the tuning command imports its report's figures there while its first gradient
    compiles)."""

    task: Callable[[], Any] | None = None
    then: Callable[[], Any] | None = None


def compile_beside(lowered, task=None):
    """``lowered.compile()``, with ``task()`` run in a thread meanwhile, and that thread
    joined before it returns; ``task`` may be a :class:`Beside`, whose ``then`` runs in this
    thread between the compilation and the join.

    XLA compiles without holding Python's lock and, on two cores, leaves part of one idle,
    so a command can do there what it needs only after the compilation:

    - the sweep command imports its figures' code (matplotlib, 0.5 s) while its chunk
      compiles (:func:`importer`), which took 0.2-1.3 s (0.7 s on average) off the README's
      cold sweep;
    - the tuning command imports its figures' code once its starting gains' validation
      sweep has compiled, while its first gradient, started before that sweep in a
      :class:`Background` thread, still compiles (:mod:`quadjax.analysis.tuning.driver`).

    The flights gain nothing from this: work beside the run or the tracing competes with
    them for the cores and for the lock (measured, not kept; see the history of docs/results.md).
    The task runs with the caller's float64 setting (JAX keeps it per thread). A task that
    fails is left to fail again where its work is needed, with that caller's own error."""
    task, then = (task.task, task.then) if isinstance(task, Beside) else (task, None)
    background = None if task is None else Background(task)
    try:
        compiled = lowered.compile()
        _quietly(then)
        return compiled
    finally:
        if background is not None:
            background.join()


class Background:
    """``task()`` in a thread from now until :meth:`join`, with the caller's float64 setting
    (JAX keeps it per thread); a task that fails is left to fail again where its work is
    needed (:func:`compile_beside`'s task, and the tuning run's first gradient, compiled
    while the run validates its starting gains)."""

    def __init__(self, task: Callable[[], Any]):
        x64 = jax.config.read("jax_enable_x64")

        def run():
            with jax.enable_x64(x64):
                _quietly(task)

        self._thread = threading.Thread(target=run, name="quadjax-beside", daemon=True)
        self._thread.start()

    def join(self):
        self._thread.join()


def _quietly(task):
    """``task()`` (if any); an exception is left to be raised again where the work is
    needed."""
    if task is None:
        return
    try:
        task()
    except Exception:  # noqa: BLE001 - raised again where the work is needed
        pass


def importer(*modules):
    """A task for :func:`compile_beside` that imports ``modules`` (names), each that fails
    left to fail again where it is imported."""

    def load():
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - raised again where the module is used
                continue

    return load


#: XLA's CPU runtime runs a loop's body as a sequence of kernels and dispatches each one
#: from its thunk executor: about 70 ns a kernel, and a closed-loop step has some 270. A
#: loop whose buffers (XLA's cost analysis of one pass) total less than this option's
#: bytes is instead compiled whole, as one function that calls its kernels directly
#: (XLA's ``SmallWhileLoopHoistingPass``; its default threshold, 1 KiB, takes no loop of
#: ours). The threshold below takes the steps' loop of any sweep chunk this machine holds.
#: Measured on 2 cores (docs/performance.md#whole-loops): sweeps ran 12-15 % (scenario 2)
#: to 32-50 % (scenario 1) faster at 512 flights a device, compiling 0.6-0.9 s longer;
#: tuning gradients ran 1.9x faster but compiled for 15 s instead of 7, since each of
#: their loops of steps (the forward, the forward with residuals, the backward) becomes
#: one large function for LLVM. So only large sweeps take it (``cli.runtime.whole_loops_pay``).
#: The numbers are the same computation's: a sweep's metrics move by float32 rounding
#: (float64 agrees to rounding, tested), and the flights of one process agree with each
#: other to the bit as before.
WHOLE_LOOPS_FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def backend_started() -> bool:
    """Whether JAX's backends are up (after it, XLA_FLAGS no longer takes effect)."""
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # a jax without it: assume a fresh process, as the CLI is
        return False
    return backends_are_initialized()


#: The bytes one pass of a tuning gradient's loop of steps reads and writes, per flight a
#: device differentiates, below which :func:`step_loops_flag` takes it whole: about twice
#: what those loops (the forward, the forward with its residuals, the backward) measure,
#: and a sixth of the backward's loop of blocks, which holds two of them and compiled
#: whole takes LLVM 15-20 s (the forward's loop of blocks, smaller, may go whole, as a
#: sweep's do). Measured (scenario 2, -O1, one device): at 32 flights the steps' loops go
#: whole between 400 and 500 kB, the backward's loop of blocks between 5 and 20 MB; 16 and
#: 128 flights at this rate ran faster (32 against 68 us a step, and 312 against 376).
STEP_LOOP_BYTES_PER_FLIGHT = 25_000


def step_loops_flag(flights_per_device: int, itemsize: int = 4) -> str:
    """The XLA flag that compiles a tuning gradient's loops of steps whole, and not the
    loops of blocks around them, for ``flights_per_device`` flights on each device in
    floats of ``itemsize`` bytes (:data:`STEP_LOOP_BYTES_PER_FLIGHT`, for float32): for
    :func:`whole_loops`, as the tuning command gives it. Their kernels no longer go one by
    one through the thunk executor. Measured on the command's run of 4 x 64 x 10 s (2
    cores, three alternated pairs): steps of 0.40-0.43 s whole at -O1, against 0.69-0.78 s
    not whole at -O3 (docs/performance.md#step-loops)."""
    threshold = STEP_LOOP_BYTES_PER_FLIGHT * max(1, int(flights_per_device)) * itemsize // 4
    return f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={threshold}"


def whole_loops(flag: str = WHOLE_LOOPS_FLAG) -> bool:
    """Compile small loops whole in this process (``flag``, by default
    :data:`WHOLE_LOOPS_FLAG`, added to ``XLA_FLAGS``): call it before JAX's first
    computation, as the sweep and tuning commands do. Returns whether the process has the
    option: False once JAX's backend has started (the option would no longer take effect,
    and XLA_FLAGS is left alone), and where the user's own XLA_FLAGS give XLA's backend
    options already (they are kept as they are)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if flag in flags.split():
        return True
    if backend_started() or "xla_backend_extra_options" in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True


def loops_whole() -> bool:
    """Whether this process's XLA_FLAGS compile small loops whole, by either flag
    (:data:`WHOLE_LOOPS_FLAG`, :func:`step_loops_flag`) or the user's own."""
    return "xla_cpu_small_while_loop_byte_threshold" in os.environ.get("XLA_FLAGS", "")


def whole_loops_active() -> bool:
    """Whether this process's XLA_FLAGS hold :data:`WHOLE_LOOPS_FLAG` (in effect where they
    were set before JAX's backend started, as :func:`whole_loops` sets them)."""
    return WHOLE_LOOPS_FLAG in os.environ.get("XLA_FLAGS", "").split()


#: Options for a sweep's chunk where the steps' loop compiles whole (:func:`whole_loops`,
#: the large sweeps). XLA's copy insertion keeps a copy of every loop-carried value that
#: two kernels read when it cannot prove their order: in the AFBC's step, the fuzzy
#: weights (read by the control law and by their own update) and the states read by
#: several kernels, 94-100 rows of the batch copied every step. Its region analysis
#: proves most of those orders and keeps 26 rows. Measured on 2 cores, 1000 x 60 s, four
#: alternated pairs (docs/performance.md#copies): 11.3-11.8 M flight-steps/s against
#: 9.5-10.8, the compilation within the noise (3.1-4.1 s against 3.2-3.8 s), the sweep
#: 0.3-0.8 s shorter. A 64-flight sweep (its loop not whole) compiled 0.3 s longer and ran
#: no faster, and the tuning gradient's steps ran no faster (0.81-0.83 s against
#: 0.74-0.79 s at 64 flights, three pairs), so neither takes it. It
#: changes no value: a copy moves bytes, and every kernel is the same (that sweep's table
#: and envelope were equal to the bit; a test compares every output of a flight).
WHOLE_LOOP_OPTIONS = {"xla_cpu_copy_insertion_use_region_analysis": True}


def whole_loop_options() -> dict | None:
    """:data:`WHOLE_LOOP_OPTIONS` where this process compiles its loops whole
    (:func:`whole_loops_active`), else None: a sweep chunk's ``jit(..., options=...)``."""
    return WHOLE_LOOP_OPTIONS if whole_loops_active() else None
