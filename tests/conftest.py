import os
import tempfile

# The default suite compiles with most of XLA's optimisations off (LLVM at -O0): about a
# quarter less time from a cold cache, which is what a new user's first run pays (260 s
# against 340 s), at a cost of about 10 % warm (143 s against 130 s; docs/performance.md#tests). The numbers are the same physics to the tests'
# tolerances; the last bits are not the users' program's, so the tests of exact bit
# equality between two compiled programs (chunkings, --processes 2, the CLI against the
# library, the key path, one device against two) and the check against the NumPy reference
# carry the ``optimized`` marker and compile as the users do (see ``_optimized``). So do
# the few tests whose time is in running small programs, not compiling them: subset
# simulation's coverage in 1,000 dimensions (30 estimates a toy): the three took 45 s at -O0,
# 9.3 s optimized, from a cold cache (docs/performance.md#tests). Set
# JAX_DISABLE_MOST_OPTIMIZATIONS=0 to run every test optimized. Read by jax at import.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

# A persistent compilation cache in the temp folder (the one .ci/run names), so that a second
# run of the suite skips XLA's compilations; JAX_COMPILATION_CACHE_DIR picks another. The
# environment variable also reaches the commands the tests start. Every compilation is
# kept: the small eager ones take about 0.1 s each to compile and a few ms to load.
_cache = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "quadjax-jax-cache")
)
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
# start JAX's backend now: one CPU device per worker, whatever the tests run first. A
# worker whose first JAX work was the CLI's main() run in-process got one device per core
# (cli.runtime.expose_cpu_cores), and its later sweeps ran on two devices: the chunk test's
# 64-flight shares then differed from 128-flight ones in their last bits (sweep.LANES)
jax.devices()
# the CLI's own cache (quadjax.app.cli.runtime.compilation_cache) stays out of the user's home, in this
# process and in the commands the tests start
os.environ.setdefault("QUADJAX_CACHE", "off")


#: the suite's own mode, as this process started it (the test's mode is set per test)
_SUITE_UNOPTIMIZED = jax.config.read("jax_disable_most_optimizations")


def pytest_collection_modifyitems(config, items):
    """The tests marked ``optimized`` run last, in collection order otherwise: a worker
    switches mode once (``_optimized`` clears JAX's in-memory caches at each switch, and
    every program after it is traced, lowered and read from the persistent cache again)."""
    items.sort(key=lambda item: item.get_closest_marker("optimized") is not None)


@pytest.fixture(autouse=True)
def _optimized(request, monkeypatch):
    """Tests marked ``optimized`` compile with XLA's optimisations on, in this process and
    in the commands they start, as users run. JAX's in-memory caches do not key on the
    option, so they are cleared where a test's mode differs from its predecessor's:
    neither mode reuses the other's programs (the persistent cache keys on it). A module
    or session fixture is built before a test's mode is set (in this process in the mode
    of the test before it, in the commands it starts in the suite's), so the marked tests
    use none whose numbers they compare."""
    unoptimized = _SUITE_UNOPTIMIZED and request.node.get_closest_marker("optimized") is None
    if unoptimized != jax.config.read("jax_disable_most_optimizations"):
        jax.clear_caches()
        jax.config.update("jax_disable_most_optimizations", unoptimized)
    monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "1" if unoptimized else "0")
    yield


@pytest.fixture(scope="session")
def scenario1_flight():
    import quadjax

    return quadjax.simulate(1)


def jit_cache_size(fn) -> int:
    """Number of compiled variants a ``jax.jit`` function holds."""
    return fn._cache_size()
