import os
import tempfile

# The default suite compiles with most of XLA's optimisations off (LLVM at -O0): about a
# quarter less CPU time from a cold cache, which is what a new user's first run pays, at a
# cost of about 10 % warm. The numbers are the same physics to the tests' tolerances; the
# last bits are not the users' program's, so the tests of exact bit equality between two
# compiled programs (chunkings, devices, the CLI against the library, the key path) and
# the check against the NumPy reference carry the ``optimized`` marker and compile as the
# users do. Set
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
# the CLI's own cache (quadjax.cli._compilation_cache) stays out of the user's home, in this
# process and in the commands the tests start
os.environ.setdefault("QUADJAX_CACHE", "off")


@pytest.fixture(autouse=True)
def _optimized(request, monkeypatch):
    """Tests marked ``optimized`` compile (in this process and in the commands they start)
    with XLA's optimisations on, as users run. JAX's in-memory caches do not key on the
    option, so they are cleared before and after: neither mode reuses the other's
    programs (the persistent cache keys on it)."""
    if request.node.get_closest_marker("optimized") is None or \
            not jax.config.read("jax_disable_most_optimizations"):  # fmt: skip
        yield
        return
    monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", True)
        jax.clear_caches()


@pytest.fixture(scope="session")
def scenario1_flight():
    import quadjax

    return quadjax.simulate(1)


def jit_cache_size(fn) -> int:
    """Number of compiled variants a ``jax.jit`` function holds."""
    return fn._cache_size()
