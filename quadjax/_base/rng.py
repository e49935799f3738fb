r"""Random draws for a batch of typed keys, components first: jax.random's, and the gusts'.

:func:`fold_in` and :func:`normal` give ``jax.random``'s own numbers, for a batch of keys
laid out batch last; a flight draws them once (its noise key, its filter's initial state),
outside the step's loop. For JAX's default Threefry keys (:func:`written_out`) they hash
the key words with :func:`threefry2x32`, as jax.random does, bit for bit (tested);
otherwise they call jax.random under ``vmap``.

:func:`counter_normals` is the gust stream, drawn every step. ``jax.random.normal(
fold_in(key, k), (5,))`` under ``vmap`` costs six Threefry hashes per step (a fold-in, then
one per 32-bit word) on batch-major counters, which XLA on CPU vectorises poorly: it made
the gust draws cost scenario 2 half a step of scenario 1. Here the Threefry-2x32 hash
(:func:`threefry2x32`) hashes the counters (k, m) of the key elementwise on ``(n, *batch)``
words and both output words are used: three hashes for five float32 normals. The bits
become normals by jax.random's map (a uniform filling a float's mantissa, then
:math:`\sqrt2\,\mathrm{erfinv}`).

Why: :func:`threefry2x32` is the hash with its 20 rounds written out
in uint32 arithmetic, equal bit for bit to JAX's primitive (``jax.extend.random.
threefry2x32_p``, tested). On CPU the primitive lowers to a rolled loop of five passes,
each reading and writing the whole ``(n, *batch)`` words through memory; written out, the
rounds fuse into one vectorised loop: 11 ns against 124 ns per flight-step for a block's
three hashes (``docs/performance.md#draws``). The same function hashes NumPy arrays, so
a sweep's keys and factors (:mod:`quadjax.analysis.sampling`) need no compiled program.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from quadjax._base.validation import fail


def as_key(key, field: str = "key"):
    """``key`` as typed keys: typed keys (``jax.random.key(seed)``) pass through, raw
    ``uint32`` keys (``jax.random.PRNGKey(seed)``, shape ``(*batch, 2)``) are wrapped with
    the default implementation, so both give the same numbers for the same seed. Anything
    else raises :class:`~quadjax._base.validation.ValidationError` naming ``field``."""
    dtype = getattr(key, "dtype", None)
    if dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key):
        return key
    shape = jnp.shape(key) if dtype is not None else None
    if dtype == jnp.uint32 and shape and shape[-1] == 2:
        return jax.random.wrap_key_data(key)
    fail(field, type(key).__name__ if dtype is None else f"an array of {dtype} {shape}",
         "a typed key (jax.random.key(seed)) or a raw key (jax.random.PRNGKey(seed), uint32 "
         "with a last axis of 2)")  # fmt: skip


def written_out(keys=None) -> bool:
    """Whether ``keys`` (by default, those ``jax.random.key`` makes) are Threefry keys under
    the counter layout this module writes out (``jax_threefry_partitionable``, JAX's
    default since 0.5). Then :func:`fold_in`, :func:`normal` and the sweeps' NumPy draws
    (:mod:`quadjax.analysis.sampling`) hash their words with :func:`threefry2x32` and give
    jax.random's numbers exactly; for other keys or layouts they call jax.random."""
    config: Any = jax.config  # its flags are attributes JAX adds at run time
    impl = config.jax_default_prng_impl if keys is None else jax.random.key_impl(keys)
    return str(impl) == "threefry2x32" and bool(config.jax_threefry_partitionable)


def fold_in_words(k1, k2, data):
    """The two words of ``jax.random.fold_in(key, d)``, for a Threefry key of words ``(k1,
    k2)`` and uint32 ``d``: the hash of the counter ``(0, d)`` (``d`` as a 64-bit seed).
    Elementwise, broadcast; NumPy or JAX arrays (:func:`threefry2x32`)."""
    return threefry2x32(k1, k2, 0 * data, data)


def random_words(k1, k2, n: int, wide: bool = False):
    """The bits of ``jax.random.bits(key, (n,))`` (uint32, or uint64 if ``wide``) for a
    Threefry key of words ``(k1, k2)`` under the written-out layout (:func:`written_out`),
    on a new leading axis: the hash of the counters ``(0, i)``, its two output words
    xor-ed (``wide``: joined). NumPy or JAX arrays."""
    xp = np if isinstance(k1, np.ndarray | np.generic) else jnp
    i = xp.arange(n, dtype=np.uint32).reshape((n,) + (1,) * np.ndim(k1))
    h1, h2 = threefry2x32(k1, k2, 0 * i, i)
    if wide:
        return (h1.astype(np.uint64) << np.uint64(32)) | h2.astype(np.uint64)
    return h1 ^ h2


def fold_in(keys, data):
    """``jax.random.fold_in(key, d)`` for every key of ``keys`` and integer ``d`` of ``data``,
    broadcast together (``data`` of shape ``(n, 1)`` and keys ``(B,)`` give ``(n, B)``)."""
    if written_out(keys):  # one fused hash (jax.random's is a loop of rounds per key)
        words = jax.random.key_data(keys)
        d = jnp.asarray(data).astype(jnp.uint32)
        return jax.random.wrap_key_data(
            jnp.stack(fold_in_words(words[..., 0], words[..., 1], d), axis=-1)
        )
    shape = jnp.broadcast_shapes(jnp.shape(data), keys.shape)
    flat_k = jnp.broadcast_to(keys, shape).reshape(-1)
    flat_d = jnp.broadcast_to(jnp.asarray(data), shape).reshape(-1)
    return jax.vmap(jax.random.fold_in)(flat_k, flat_d).reshape(shape)


def normal(keys, n: int, dtype=None):
    """Standard normals ``(n, *keys.shape)``: ``jax.random.normal(key, (n,), dtype)`` of every
    key of the batch, components first."""
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    if written_out(keys):
        words = jax.random.key_data(keys)
        bits = random_words(words[..., 0], words[..., 1], n, jnp.finfo(dtype).bits == 64)
        return normals_from_bits(bits, dtype)
    draws = jax.vmap(lambda k: jax.random.normal(k, (n,), dtype))(keys.reshape(-1))
    return draws.T.reshape((n,) + keys.shape)


def normals_from_bits(bits, dtype):
    """jax.random's bits-to-normal map: fill a float's mantissa in [1, 2), shift to a uniform
    in (-1, 1), then sqrt(2) erfinv."""
    finfo = jnp.finfo(dtype)
    uint = bits.dtype
    one_bits = np.array(1.0, dtype).view(np.dtype(uint))
    mant = lax.shift_right_logical(bits, jnp.array(finfo.bits - finfo.nmant, uint))
    floats = lax.bitcast_convert_type(mant | jnp.asarray(one_bits, uint), dtype) - jnp.array(
        1.0, dtype
    )
    lo = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    hi = np.array(1.0, dtype)
    u = lax.max(jnp.asarray(lo), floats * jnp.asarray(hi - lo) + jnp.asarray(lo))
    return lax.mul(jnp.asarray(np.sqrt(2), dtype), lax.erf_inv(u))


#: Threefry-2x32's rotation amounts, four rounds each, alternating (Salmon et al. 2011,
#: the Random123 constants JAX uses), and its key-schedule parity constant.
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


#: The hash's operations on NumPy arrays (the sweeps' draws) and on JAX arrays: lax's own,
#: not the ``jnp`` operators, each of which is a small jitted function that costs four
#: times as much to trace and lower (0.3 ms an operation; a hash has about 110).
_NUMPY_OPS = (np.add, np.bitwise_xor, np.bitwise_or, np.left_shift, np.right_shift)
_LAX_OPS = (lax.add, lax.bitwise_xor, lax.bitwise_or, lax.shift_left, lax.shift_right_logical)


def threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 hash (20 rounds) of the counter words ``(x1, x2)`` under the key
    ``(k1, k2)``, elementwise on uint32 arrays (broadcast together): the two output words,
    equal bit for bit to ``jax.extend.random.threefry2x32_p``. On JAX arrays its rounds
    fuse into one loop (the module docstring); on NumPy arrays it needs no compilation
    (the sweeps' draws, :mod:`quadjax.analysis.sampling`)."""
    on_numpy = all(isinstance(v, np.ndarray | np.generic) for v in (k1, k2, x1, x2))
    add, xor, or_, shl, shr = _NUMPY_OPS if on_numpy else _LAX_OPS
    k1, k2, x1, x2 = (np if on_numpy else jnp).broadcast_arrays(k1, k2, x1, x2)

    def rotl(v, r):
        return or_(shl(v, np.uint32(r)), shr(v, np.uint32(32 - r)))

    ks = (k1, k2, xor(xor(k1, k2), _PARITY))
    x1, x2 = add(x1, ks[0]), add(x2, ks[1])
    for i in range(5):  # five groups of four rounds, a key injection after each
        for r in _ROTATIONS[i % 2]:
            x1 = add(x1, x2)
            x2 = xor(x1, rotl(x2, r))
        x1 = add(x1, ks[(i + 1) % 3])
        x2 = add(add(x2, ks[(i + 2) % 3]), np.uint32(i + 1))
    return x1, x2


def counter_words(keys, counter, n: int, wide: bool = False) -> list:
    """The random words behind :func:`counter_normals`: ``n`` arrays (uint32, or uint64 if
    ``wide``) of the broadcast of ``keys.shape`` and ``jnp.shape(counter)``, the Threefry
    hash of each key at the counter pairs ``(counter, m)``: both output words of each hash
    used (``ceil(n / 2)`` hashes), or, ``wide``, one hash per word, its two words joined."""
    shape = jnp.broadcast_shapes(keys.shape, jnp.shape(counter))
    words32 = jax.random.key_data(keys)  # (*keys.shape, 2) uint32
    k1, k2 = (jnp.broadcast_to(words32[..., i], shape) for i in (0, 1))
    c = jnp.broadcast_to(jnp.asarray(counter).astype(jnp.uint32), shape)
    words = []
    for m in range(n if wide else -(-n // 2)):
        h1, h2 = threefry2x32(k1, k2, c, jnp.full(shape, m, jnp.uint32))
        if wide:
            words.append((h1.astype(jnp.uint64) << np.uint64(32)) | h2.astype(jnp.uint64))
        else:
            words.extend([h1, h2])
    return words[:n]


def counter_normals(keys, counter, n: int, dtype=None, axis: int = 0):
    """``n`` standard normals per (key, counter) pair, stacked on ``axis`` of ``shape``, the
    broadcast of ``keys.shape`` and ``jnp.shape(counter)`` (by default ``(n, *shape)``): the
    words of :func:`counter_words` (float32: ``ceil(n / 2)`` hashes for ``n`` normals;
    float64: one per normal, its two words making 64 bits) through jax.random's
    bits-to-normal map (:func:`normals_from_bits`). A pure function of (key, counter), the
    gust stream of :mod:`quadjax.models.wind`: half the hashes of ``normal(fold_in(key,
    counter), (n,))``."""
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    words = counter_words(keys, counter, n, jnp.finfo(dtype).bits == 64)
    # each word becomes a normal on its own array, then they are stacked: the same map on
    # the stacked words ran 3x slower (docs/performance.md#draws)
    return jnp.stack([normals_from_bits(w, dtype) for w in words], axis=axis)


def block_normals(keys, k0, steps: int, n: int, dtype=None, hold=1):
    """The per-step streams of ``steps`` consecutive steps from step ``k0``: ``(steps, n,
    *keys.shape)``, step k's being ``counter_normals(keys, k // hold, n)`` (``hold`` > 1
    repeats each draw for that many steps; shared, or broadcasting against the batch). Drawn
    once per block of steps (outside the step's loop); a step's draws depend on (key, k)
    alone."""
    ks = (k0 + jnp.arange(steps, dtype=jnp.int32)).reshape((steps,) + (1,) * keys.ndim)
    ks = ks // jnp.asarray(hold, jnp.int32)
    return counter_normals(keys, ks, n, dtype, axis=1)
