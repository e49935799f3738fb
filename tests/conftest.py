import os

import jax
import pytest

# A persistent compilation cache makes reruns (and CI on the same machine) faster.
_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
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
