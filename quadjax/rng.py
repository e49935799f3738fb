r"""Batch-last Threefry draws for a batch of keys: jax.random's numbers, and the gust stream.

``jax.random.normal(key, (n,))`` for each key of a batch, under ``vmap``, runs the Threefry
hash on batch-major ``(B, n)`` counters, which XLA on CPU vectorises poorly: in a sweep the
gust draws cost scenario 2 about half a step more than scenario 1. Here the same hash
(``jax.extend.random.threefry2x32_p``, JAX's own primitive) runs elementwise on
``(n, *batch)`` words, so it fuses and vectorises like the rest of the step.

The draws are JAX's own (``jax_threefry_partitionable``, the default since JAX 0.5):
``fold_in(key, d)`` hashes the counter ``(0, d)``; 32-bit random bits ``j`` of a key are
``h1 ^ h2`` of the hash of ``(0, j)`` (64-bit: ``h1 << 32 | h2``); a uniform fills the
mantissa of a float in [1, 2); a normal is :math:`\sqrt2\,\mathrm{erfinv}(u)` with ``u``
uniform in (-1, 1). ``tests/test_wind.py`` checks :func:`fold_in` and :func:`normal`
against ``jax.random``, and with the option off they fall back to ``vmap`` of
``jax.random``. :func:`counter_normals` is the gusts' own stream (hashes of counters, both
output words used), which costs half the hashes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.random import threefry2x32_p


def _fast() -> bool:
    return bool(jax.config.jax_threefry_partitionable)


def _words(keys):
    """A batch of typed Threefry keys as its two uint32 words, each of shape ``keys.shape``."""
    data = jax.random.key_data(keys)
    return data[..., 0], data[..., 1]


def _keys(w1, w2, like):
    return jax.random.wrap_key_data(jnp.stack([w1, w2], axis=-1), impl=jax.random.key_impl(like))


def fold_in(keys, data):
    """``jax.random.fold_in(key, d)`` for every key of ``keys`` and integer ``d`` of ``data``,
    broadcast together (``data`` of shape ``(n, 1)`` and keys ``(B,)`` give ``(n, B)``)."""
    shape = jnp.broadcast_shapes(jnp.shape(data), keys.shape)
    if not _fast():
        flat_k = jnp.broadcast_to(keys, shape).reshape(-1)
        flat_d = jnp.broadcast_to(jnp.asarray(data), shape).reshape(-1)
        return jax.vmap(jax.random.fold_in)(flat_k, flat_d).reshape(shape)
    k1, k2 = (jnp.broadcast_to(w, shape) for w in _words(keys))
    d = jnp.broadcast_to(jnp.asarray(data).astype(jnp.uint32), shape)
    o1, o2 = threefry2x32_p.bind(k1, k2, jnp.zeros(shape, jnp.uint32), d)
    return _keys(o1, o2, keys)


def _normals_from_bits(bits, dtype):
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


def normal(keys, n: int, dtype=None):
    """Standard normals ``(n, *keys.shape)``: ``jax.random.normal(key, (n,), dtype)`` of every
    key of the batch, components first."""
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    if not _fast():
        flat = keys.reshape(-1)
        draws = jax.vmap(lambda k: jax.random.normal(k, (n,), dtype))(flat)
        return draws.T.reshape((n,) + keys.shape)
    k1, k2 = _words(keys)
    nb = keys.ndim
    shape = (n,) + keys.shape
    k1, k2 = (jnp.broadcast_to(k[None], shape) for k in (k1, k2))
    lo_count = jnp.broadcast_to(jnp.arange(n, dtype=jnp.uint32).reshape((n,) + (1,) * nb), shape)
    h1, h2 = threefry2x32_p.bind(k1, k2, jnp.zeros(shape, jnp.uint32), lo_count)
    if jnp.finfo(dtype).bits == 64:
        bits = (h1.astype(jnp.uint64) << np.uint64(32)) | h2.astype(jnp.uint64)
    else:
        bits = h1 ^ h2
    return _normals_from_bits(bits, dtype)


def counter_normals(keys, counter, n: int, dtype=None):
    """``n`` standard normals per (key, counter) pair, ``(n, *shape)`` with ``shape`` the
    broadcast of ``keys.shape`` and ``jnp.shape(counter)``: the Threefry hash of the key at
    the counter pairs ``(counter, m)``, both output words used (float32: ``ceil(n / 2)``
    hashes for ``n`` normals; float64: one per normal, its two words making 64 bits), and
    jax.random's bits-to-normal map. A pure function of (key, counter), the gust stream of
    :mod:`quadjax.wind`: half the hashes of ``normal(fold_in(key, counter), (n,))``."""
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    shape = jnp.broadcast_shapes(keys.shape, jnp.shape(counter))
    k1, k2 = (jnp.broadcast_to(w, shape) for w in _words(keys))
    c = jnp.broadcast_to(jnp.asarray(counter).astype(jnp.uint32), shape)
    wide = jnp.finfo(dtype).bits == 64
    words = []
    for m in range(n if wide else -(-n // 2)):
        h1, h2 = threefry2x32_p.bind(k1, k2, c, jnp.full(shape, m, jnp.uint32))
        if wide:
            words.append((h1.astype(jnp.uint64) << np.uint64(32)) | h2.astype(jnp.uint64))
        else:
            words.extend([h1, h2])
    return _normals_from_bits(jnp.stack(words[:n]), dtype)
