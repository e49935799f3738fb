"""The batch axis over devices: a 1-D mesh, sharding a pytree's last axis over it, and a
process's contiguous share of a batch (the sweeps, tuning, the searches and the rare-event
estimators use them alike), and the memory a device has free."""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from quadjax._base.validation import fail


def partition(count: int, process_index: int, process_count: int) -> range:
    """The contiguous share of ``range(count)`` that process ``process_index`` computes."""
    if not 0 <= process_index < process_count:
        fail("process_index", process_index, f"an integer in [0, {process_count})")
    base, extra = divmod(count, process_count)
    start = process_index * base + min(process_index, extra)
    return range(start, start + base + (process_index < extra))


def device_mesh(devices=None) -> Mesh:
    """The 1-D mesh (axis ``batch``) of ``devices`` (default: the local ones) that batches
    are split over."""
    return Mesh(np.asarray(jax.local_devices() if devices is None else devices), ("batch",))


def per_device(batch: int, n_devices: int) -> int:
    """The flights of a batch that each of ``n_devices`` holds under :func:`shard_last`: a
    share where the batch divides evenly, else the whole batch on one device."""
    return batch // n_devices if batch % n_devices == 0 else batch


def shard_last(tree):
    """Every leaf's last (batch) axis split over the local devices where it divides evenly
    (the sweep's layout; the CLI makes a CPU's cores its devices)."""
    return _last_split(tree, jax.device_put)


def constrain_last(tree):
    """:func:`shard_last`'s layout asked of a traced function's values
    (``with_sharding_constraint``): each device computes its share of them, and the
    function's outputs come back already in that layout."""
    return _last_split(tree, jax.lax.with_sharding_constraint)


def _last_split(tree, place):
    mesh, n = device_mesh(), len(jax.local_devices())

    def put(x):
        if x is None or x.ndim == 0 or x.shape[-1] % n:  # per_device's rule
            return x
        return place(x, NamedSharding(mesh, PartitionSpec(*([None] * (x.ndim - 1)), "batch")))

    return jax.tree_util.tree_map(put, tree)


def free_bytes() -> int:
    """Memory free to one device: its own report, or (CPU devices report nothing) the
    machine's available memory."""
    try:
        stats = jax.local_devices()[0].memory_stats() or {}
        free = stats.get("bytes_limit", 0) - stats.get("bytes_in_use", 0)
    except Exception:  # noqa: BLE001 - CPU devices report nothing
        free = 0
    if free <= 0:
        free = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    return int(free)
