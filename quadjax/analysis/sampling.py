r"""Random draws of sweeps and tuning: keys and perturbation factors from (seed, index).

Trajectory ``i`` of a set with base seed ``BASE`` uses the key ``fold_in(key(BASE), i)``
alone: ``fold_in(., 0)`` is its gust key, ``fold_in(., 1)`` draws four uniforms ``r`` whose
first three give the inertia factors ``1 + F (2 r - 1)`` and whose last gives the mass
factor (with its own spread). A trajectory's draws therefore do not depend on the size of
the set, the chunk size, the number of devices or of hosts. Tuning and its validation draw
from streams (:func:`stream_seed`) that a sweep with the same base seed never uses.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import rng
from quadjax.loop import disturbance
from quadjax.loop.disturbance import perturb  # noqa: F401 - the sweeps' and tuner's spelling

TRAIN_STREAM = 0x5EED
VALIDATION_STREAM = 0x7A11
TAIL_STREAM = 0x7A1E  # tuning's tail screen (quadjax.analysis.tuning.validation)
#: The base seed of held-out sweeps: ``quadjax compare`` and the tuning report judge on it.
HELD_OUT_SEED = 4242


def stream_seed(base_seed: int, stream: int) -> int:
    """The base seed of a named stream derived from ``base_seed``."""
    return (base_seed * 1_000_003 + stream) % (2**31 - 1)


def trajectory_keys(base_seed: int, indices):
    """(gust key, factor key) of each trajectory index: a pure function of (BASE, i)."""
    if not rng.written_out():  # another key type or counter layout: jax.random's own
        keys = jax.vmap(lambda d: jax.random.fold_in(jax.random.key(base_seed), d))(_u32(indices))
        return rng.fold_in(keys, 0), rng.fold_in(keys, 1)
    gust, factor = _key_words(base_seed, indices)
    return jax.random.wrap_key_data(jnp.asarray(gust)), jax.random.wrap_key_data(
        jnp.asarray(factor)
    )


def spreads(inertia_spread: float, mass_spread: float = 0.0, dtype: Any = np.float64) -> np.ndarray:
    """The half-widths (4,) of the factors' box: inertia x, y, z, then mass."""
    return np.asarray([inertia_spread] * 3 + [mass_spread], dtype)


def sample_factors(base_seed: int, indices, inertia_spread: float, mass_spread: float = 0.0):
    """Perturbation factors (n, 4): inertia x, y, z and mass, from (BASE, i) alone."""
    if rng.written_out():
        r = _uniforms(_key_words(base_seed, indices)[1])
    else:
        fkeys = trajectory_keys(base_seed, indices)[1]
        r = np.asarray(jax.vmap(lambda k: jax.random.uniform(k, (4,), jnp.float32))(fkeys))
    spread = spreads(inertia_spread, mass_spread, np.float32)
    return np.asarray(1.0 + spread * (2.0 * r - 1.0), dtype=np.float64)  # float32 arithmetic


def _u32(indices):
    return np.atleast_1d(np.asarray(indices, np.uint32))


# The draws in NumPy, with the hash quadjax._base.rng writes out: jax.random's numbers bit for bit
# (tests/test_sweep.py), and nothing to compile. jax.random's own lowers each hash to a loop
# of rounds; its two programs (keys, uniforms) took 0.8 s of a cold sweep command to
# trace and compile, a twentieth of its time.
def _key_words(base_seed: int, indices):
    """The words (n, 2) of ``fold_in(fold_in(key(base_seed), i), j)`` for j = 0 (gust) and
    1 (factors), of every index i."""
    root = np.asarray(jax.random.key_data(jax.random.key(base_seed)), np.uint32)
    k1, k2 = rng.fold_in_words(root[0], root[1], _u32(indices))
    return tuple(np.stack(rng.fold_in_words(k1, k2, np.uint32(j)), axis=-1) for j in (0, 1))


def _uniforms(words):
    """``jax.random.uniform(key, (4,), float32)`` (n, 4) of keys with words ``words`` (n, 2):
    the bits' top 23 as a float's mantissa in [1, 2), minus 1."""
    bits = rng.random_words(words[:, 0], words[:, 1], 4).T  # (n, 4)
    return ((bits >> np.uint32(9)) | np.uint32(0x3F800000)).view(np.float32) - np.float32(1.0)


def draw_disturbance(base_seed: int, indices, inertia_spread: float, mass_spread: float,
                     params, config) -> disturbance.Disturbance:  # fmt: skip
    """The :class:`~quadjax.loop.disturbance.Disturbance` (batch last) of trajectories
    ``indices``: what a sweep with this base seed and these spreads flies for them."""
    gkeys, _ = trajectory_keys(base_seed, indices)
    fac = sample_factors(base_seed, indices, inertia_spread, mass_spread)
    return disturbance.draw(gkeys, jnp.asarray(fac.T, jnp.result_type(float)), params, config)
