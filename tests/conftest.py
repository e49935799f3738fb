import os
import tempfile

import jax
import pytest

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


@pytest.fixture(scope="session")
def scenario1_flight():
    import quadjax

    return quadjax.simulate(1)


def jit_cache_size(fn) -> int:
    """Number of compiled variants a ``jax.jit`` function holds."""
    return fn._cache_size()
