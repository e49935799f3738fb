"""The command line's runtime policy: XLA's flags (a CPU's cores as devices, loops compiled
whole where they pay), the persistent compilation cache, several processes on one sweep,
and the heap left to the process's exit."""

from __future__ import annotations

import gc
import os
import re
import warnings
from pathlib import Path

import jax

from quadjax._base import compiling
from quadjax._base.sharding import per_device
from quadjax._base.validation import ValidationError
from quadjax.analysis import distributed, elasticities, falsification, reliability
from quadjax.analysis.tuning.driver import step_flights_per_device
from quadjax.app.cli.parser import (
    FAILURE_FIELDS,
    SENSITIVITY_FIELDS,
    WORST_CASE_FIELDS,
    _spec_kwargs,
    _tune_spec,
)
from quadjax.loop.scenarios import get_scenario

#: The commands whose loops are compiled whole (compiling.WHOLE_LOOPS_FLAG, every loop
#: below 1 GB): the sweeps. Gradients compile 2-2.5x slower with it, as their loops of
#: blocks go whole too: tuning's steps ran 1.8-2x faster, but the README's tuning run took
#: 46 s against 39 s (its first step 26 s against 10 s), and the searches (worst-case,
#: failure-prob) 38 against 25 s and 26 against 18 s in small runs. So the commands that
#: differentiate flights take their loops of steps alone (:func:`gradient_loops_flag`).
#: A single flight (simulate) gained nothing (docs/performance.md#whole-loops).
WHOLE_LOOP_COMMANDS = ("sweep", "compare")

#: ... and only a sweep of at least this many flight-steps: whole loops compile 0.2-0.9 s
#: longer and save 12-50 % of the flights' time, which repays that from about 2 s of
#: flights (a 64-flight sweep of 10 s flies in 0.10 s whole against 0.14 s, and finishes
#: sooner without). The README's sweep has 60 M.
WHOLE_LOOPS_MIN_FLIGHT_STEPS = 20_000_000


def whole_loops_pay(a) -> bool:
    """Whether command ``a`` (parsed, not yet validated) compiles its loops whole: a sweep
    or compare of at least :data:`WHOLE_LOOPS_MIN_FLIGHT_STEPS` (one sweep's flights
    times their steps). Bad values say no here and fail in the command's own checks."""
    if a.command not in WHOLE_LOOP_COMMANDS:
        return False
    try:
        config = get_scenario(getattr(a, "scenario", 2)).config
        steps = (a.duration or config.duration) / config.dt
        return a.count * steps >= WHOLE_LOOPS_MIN_FLIGHT_STEPS
    except (TypeError, ValueError, ValidationError):
        return False


def expose_cpu_cores():
    """On CPU, expose every core as a JAX device unless the user configured XLA already.

    Only before JAX creates its backend (the first computation); after it the devices are
    fixed, and ``main()`` called in a session that has computed already (a notebook, the
    tests) leaves XLA_FLAGS alone, for the commands that session starts later too. In a
    session that has not, the whole session gets one device per core, as a CLI process."""
    if compiling.backend_started():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and not os.environ.get("JAX_PLATFORMS"):
        n = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def compilation_cache() -> Path | None:
    """Keep compiled flights between commands: JAX's persistent compilation cache in the
    user's cache folder (``$XDG_CACHE_HOME/quadjax/jax``, by default under ``~/.cache``),
    unless ``JAX_COMPILATION_CACHE_DIR`` names another (JAX reads it itself) or
    ``QUADJAX_CACHE=off``. A command's second run then skips XLA's compilation; the flight
    is still traced. An unwritable folder leaves the cache off, and a cache entry that
    cannot be read or written (a full disk) is JAX's loss alone, not a warning: the
    command's own errors stay one line. Returns the folder used."""
    warnings.filterwarnings("ignore", "Error (reading|writing) persistent compilation cache")
    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or \
            os.environ.get("QUADJAX_CACHE", "").strip().lower() in ("off", "0", "no", "false"):  # fmt: skip
        return None
    path = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "quadjax" / "jax"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # every compilation, not only those over JAX's default second: a sweep's few small
    # eager ones cost about 0.1 s each to compile and a few ms to load
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def _cores() -> int:
    """CPU cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _processes(value: str) -> int:
    """``--processes``: 'auto' or 1 .. the cores (each local process needs a core as its
    device)."""
    if value == "auto":
        return distributed.AUTO_PROCESSES
    cores = _cores()
    try:
        n = int(value)
    except ValueError:
        n = 0
    if not 1 <= n <= cores:
        raise ValidationError(f"processes = {value!r}: this machine has {cores} CPU core(s) "
                              f"and each process needs one as its device: expected an integer "
                              f"in [1, {cores}] or 'auto'", "processes")  # fmt: skip
    return n


def _without(argv: list[str], flag: str, takes_value: bool) -> list[str]:
    """``argv`` with ``flag`` (and its value) removed, in both ``--f v`` and ``--f=v`` forms."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == flag:
            skip = takes_value
        elif not arg.startswith(flag + "="):
            out.append(arg)
    return out


def gradient_flights_per_device(a, n_devices: int) -> int | None:
    """The most flights one device differentiates at once in command ``a`` (parsed, not yet
    validated), or None where it takes no gradient: a tuning step by adam
    (:func:`quadjax.analysis.tuning.driver.step_flights_per_device`), a worst-case search's
    starts, a sensitivity's flights, FORM's starts (``failure-prob --method form|is``),
    each batch split over the devices as ``shard_last`` splits it (``per_device``). An
    adversarial tuning run gets None: its ascent differentiates the few hardened flights,
    and at their size the backward's loop of blocks would compile whole too (LLVM's 15-20
    s for it)."""
    if a.command == "tune":
        if a.method != "adam" or a.adversarial:
            return None
        return step_flights_per_device(_tune_spec(a), len(a.scenario), n_devices)
    batch = {
        "worst-case": lambda: falsification.WorstCaseSpec(**_spec_kwargs(
            a, *WORST_CASE_FIELDS)).starts,
        "sensitivity": lambda: elasticities.SensitivitySpec(**_spec_kwargs(
            a, *SENSITIVITY_FIELDS)).count,
        "failure-prob": lambda: reliability.FailureSpec(**_spec_kwargs(
            a, *FAILURE_FIELDS)).form_starts if a.method in ("form", "is") else None,
    }.get(a.command)  # fmt: skip
    flights = None if batch is None else batch()
    return None if flights is None else per_device(flights, n_devices)


#: The most flights a device may fly forward in a loop that the gradient's flag compiles
#: whole, per flight it differentiates: a worst-case search's trials (``starts x trials``,
#: five times its starts by default). The flag's threshold grows with them, and it must
#: stay below the gradient's loop of blocks (at least 156 kB a flight, 6 times the
#: threshold's 25 kB: compiling.STEP_LOOP_BYTES_PER_FLIGHT), which LLVM takes 15-20 s to
#: compile whole. Measured (scenario 2, 16 starts x 10 s, 80 trials, 2 cores): the trials'
#: batch flew in 43 ms against 103 ms, the gradient's steps and compilation unchanged
#: (docs/performance.md#worst-case).
FORWARD_PER_GRADIENT_FLIGHT = 5


def forward_flights_per_device(a, n_devices: int) -> int | None:
    """The most flights one device flies forward in one batch beside the gradient, in
    command ``a`` (parsed, not yet validated): a worst-case search's trials and random
    batch (``WorstCaseSpec.batch``), split as :func:`gradient_flights_per_device` splits;
    None for other commands."""
    if a.command != "worst-case":
        return None
    return per_device(
        falsification.WorstCaseSpec(**_spec_kwargs(a, *WORST_CASE_FIELDS)).batch, n_devices
    )


def gradient_loops_flag(a) -> str | None:
    """For a command that differentiates flights on the CPU (parsed, not yet validated):
    the XLA flag that compiles its gradient's loops of steps whole for the flights each
    device differentiates (:func:`gradient_flights_per_device`, with the devices
    :func:`expose_cpu_cores` gives; :func:`quadjax._base.compiling.step_loops_flag`), one
    rule for the tuner and the searches, sized up for a forward batch beside it
    (:func:`forward_flights_per_device`, at most :data:`FORWARD_PER_GRADIENT_FLIGHT` times
    as many); None for other commands and platforms. Bad values say None here and fail in
    the command's own checks."""
    if os.environ.get("JAX_PLATFORMS", "cpu") != "cpu":
        return None
    found = re.search(
        r"xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", "")
    )
    devices = int(found.group(1)) if found else 1
    try:
        flights = gradient_flights_per_device(a, devices)
        forward = forward_flights_per_device(a, devices) if flights else None
    except (TypeError, ValueError, ValidationError):
        return None
    if flights is None:
        return None
    if forward is not None:
        flights = max(flights, min(forward, FORWARD_PER_GRADIENT_FLIGHT * flights))
    return compiling.step_loops_flag(flights, 8 if jax.config.read("jax_enable_x64") else 4)


def freeze_heap(a):
    """Leave every object made so far to Python's exit, not its cyclic collector, where the
    command runs as its own process (``quadjax ...``, ``python -m quadjax``): a caller of
    ``main(argv)``, such as the tests, keeps its collector as it was.

    After a command's flights the heap holds JAX's traced and compiled programs, hundreds
    of thousands of objects, and each full collection walks them all: while the report's
    figures are drawn, and once more as the interpreter exits. Frozen (``gc.freeze``), they
    are never walked again; the process ends soon after. Measured on the README's sweep at
    10 s, 2 cores: the exit 0.12-0.15 s against 0.38-0.56 s, the report 0.55-0.57 s against
    0.64-0.73 s (docs/performance.md#process)."""
    if a.own_process:
        gc.freeze()
