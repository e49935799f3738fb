r"""The batch-last layout of every array in the loop, and its few helpers.

Every state, input and output of a step is laid out **components first, batch last**: a
pose is ``(6, *batch)``, the fuzzy weights ``(6, 9, *batch)``, a rotor-force vector
``(4, *batch)``, a scalar per flight ``batch``. One flight is the batch shape ``()``, a
sweep chunk ``(B,)``: the same functions run both (there is no second copy of the physics
for speed). Every formula is elementwise over the batch, and the component axes are taken
apart by indexing (``x[0]``) and put together by ``jnp.stack`` on axis 0, never reduced
with ``sum(axis=...)`` over an axis of 3 or 6: so XLA fuses a whole step into a few loops
over the contiguous batch axis, which is what vectorises on a CPU (a batch-major ``(B, 6)``
layout gives dozens of small, poorly vectorised loops).

Parameters broadcast against the state by trailing axes: a shared gain ``(6,)`` is lifted
to ``(6, 1)`` for a batch of rank 1, a shared scalar ``()`` to ``(1,)``, and a
per-trajectory one is ``(6, B)`` or ``(B,)`` (:func:`conform`). The step counter and the
time are shared scalars, so the reference is evaluated once per step for the whole batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from quadjax._base.compiling import jit


def lift(x, batch_ndim: int):
    """``x`` with ``batch_ndim`` trailing singleton axes (broadcasts against a batch)."""
    x = jnp.asarray(x)
    return x.reshape(x.shape + (1,) * batch_ndim)


def broadcast(x, batch_shape: tuple):
    """A shared array ``x`` (components only) broadcast to ``x.shape + batch_shape``."""
    x = jnp.asarray(x)
    return jnp.broadcast_to(lift(x, len(batch_shape)), x.shape + tuple(batch_shape))


def zeros(core_shape, batch_shape: tuple, dtype=None):
    """Zeros of ``core_shape + batch_shape``."""
    return jnp.zeros(tuple(core_shape) + tuple(batch_shape), dtype)


def conform(tree, core_ndim: int, batch_shape: tuple, name: str):
    """Every leaf of ``tree`` (whose components have ``core_ndim`` axes) in the layout: a
    shared leaf (``core_ndim`` axes) is lifted, a batched one (``core_ndim + len(batch)``
    axes, trailing axes broadcastable to ``batch_shape``) is kept. Anything else raises
    ``ValueError`` naming the leaf (a static shape error, found while tracing)."""
    nb = len(batch_shape)

    def one(path, x):
        x = jnp.asarray(x)
        if x.ndim == core_ndim:
            return lift(x, nb)
        if x.ndim == core_ndim + nb:
            try:
                jnp.broadcast_shapes(x.shape[core_ndim:], tuple(batch_shape))
                return x
            except ValueError:
                pass
        raise ValueError(
            f"{name}{jax.tree_util.keystr(path)} has shape {x.shape}: expected {core_ndim} "
            f"component axes, optionally followed by the batch shape {tuple(batch_shape)}"
        )

    return jax.tree_util.tree_map_with_path(one, tree)


def select(cond, on_true, on_false):
    """``jnp.where(cond, on_true, on_false)``, the same numbers and derivatives, as one
    ``lax.select``: the three broadcast together, and a Python scalar takes the other
    value's dtype. ``jnp.where`` is a jitted wrapper, so each call is a nested jaxpr that
    tracing, differentiation and lowering each visit again; the step's divergence guard,
    sines and fuzzy sets call it 160-odd times in a gradient, about 15 % of its tracing.
    Two Python scalars go to ``jnp.where`` itself, which keeps their weak type."""
    if all(isinstance(v, (int, float)) for v in (on_true, on_false)):
        return jnp.where(cond, on_true, on_false)
    dtype = jnp.result_type(on_true, on_false)
    on_true, on_false = jnp.asarray(on_true, dtype), jnp.asarray(on_false, dtype)
    shape = jnp.broadcast_shapes(jnp.shape(cond), on_true.shape, on_false.shape)
    return lax.select(*(jnp.broadcast_to(x, shape) for x in (cond, on_true, on_false)))


@jit
def take_last(tree, i):
    """Flight(s) ``i`` of a pytree whose leaves have one batch axis, the last: ``i`` a
    non-negative int (the axis dropped) or an array of them (the flights in that order).
    One compiled program per tree of shapes, whatever the index: indexing op by op
    (``x[..., i]``) compiled a few small programs per leaf shape the first time, some
    hundred in a cold search command."""
    return jax.tree_util.tree_map(lambda x: jnp.take(x, i, axis=-1), tree)
