r"""Monte-Carlo robustness sweeps: execution in jit-compiled chunks sharded over every local
device, and resume.

What a sweep computes is a :class:`SweepSpec` (how many trajectories, the spreads, the base
seed) applied to a scenario; the draws of trajectory ``i`` come from (seed, i) alone
(:mod:`quadjax.analysis.sampling`), so results do not depend on the sweep's size, the chunk size, the
number of devices or of hosts.

Execution: each chunk is one jitted batch :func:`~quadjax.loop.closed_loop.rollout` (batch-last,
:mod:`quadjax._base.layout`) with the batch axis sharded over a 1-D device mesh
(``jax.sharding``). On a CPU-only machine the CLI exposes every core as a
device (``--xla_force_host_platform_device_count``) unless the user set ``XLA_FLAGS`` or
``JAX_PLATFORMS``. Metrics are computed in the graph, so memory is O(chunk), not
O(chunk x steps). Finished chunks are saved under ``DIR/chunks/`` a segment of whole chunks
a file (:data:`SEGMENT_FLIGHT_STEPS`, about ten seconds of work), named by the hash of the
spec and the scenario, each with a checksum and that hash inside
(:func:`quadjax._base.files.write_checked_npz`); ``resume=True`` reuses those that verify, which
gives exactly the results of an uninterrupted run, and sets aside (renames) and recomputes
any that do not.

Multi-host: start every process with ``jax.distributed.initialize(...)`` and call
:func:`run_sweep` in each; process ``p`` of ``P`` takes the contiguous share
:func:`partition` ``(count, p, P)`` of the trajectories, and the metrics are gathered with
``multihost_utils.process_allgather`` so that every process holds (and process 0 writes)
the whole table.

The table has the columns :data:`COLUMNS`: the index, the base seed, the four
perturbation factors, then every metric of :data:`quadjax.loop.metrics.TABLE`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec

from quadjax._base import files
from quadjax._base.compiling import compile_beside, jit, whole_loop_options, whole_loops_active
from quadjax._base.numerics import finite_or_none
from quadjax._base.progress import Progress
from quadjax._base.sharding import device_mesh, free_bytes, partition
from quadjax._base.validation import (
    Spec,
    ValidationError,
    check_count,
    check_range,
    fail,
    inertia_spread_field,
    mass_spread_field,
    seed_field,
    spec_field,
)
from quadjax.analysis import statistics
from quadjax.analysis.sampling import perturb, sample_factors, trajectory_keys
from quadjax.loop import metrics
from quadjax.loop.closed_loop import block_length, position_error, rollout
from quadjax.loop.scenarios import Scenario
from quadjax.params import as_arrays

DRAW_COLUMNS = ("index", "seed", "inertia_x", "inertia_y", "inertia_z", "mass")
COLUMNS = DRAW_COLUMNS + metrics.NAMES
_BOOL_COLUMNS = frozenset(m.name for m in metrics.TABLE if m.kind is bool)
_BYTES_PER_TRAJ = 64 * 1024  # conservative device memory per trajectory in a chunk


CHUNKS = "chunks"  # the folder of a sweep's checked chunk files, under its --out

#: The most flights whose table the sweep command holds in memory (248 MB at 31 float64
#: columns); a larger sweep in one process reads its rows back from its segment files for
#: the summary, table.npz, the figures and metrics.csv (``run_sweep(hold=False)``), so its
#: memory does not grow with its flights (docs/performance.md#segments).
HOLD_MAX_FLIGHTS = 1_000_000


@dataclasses.dataclass(frozen=True)
class SweepSpec(Spec):
    """What a sweep computes on a scenario (validated on construction)."""

    count: int = spec_field(256, "number of trajectories", flag="--seeds")
    inertia_spread: float = inertia_spread_field()
    mass_spread: float = mass_spread_field()
    base_seed: int = seed_field()
    envelope: int = spec_field(0, "also record the time series of the first K trajectories")

    def __post_init__(self):
        self._check("count", check_count, 2**31, " (one seed per flight)", field="seeds")
        for name in ("inertia_spread", "mass_spread"):
            self._check(name, check_range, 0.0, 1.0)
        self._seed("base_seed", "seed")
        if (
            isinstance(self.envelope, bool)
            or not isinstance(self.envelope, int)
            or self.envelope < 0
        ):
            fail("envelope", self.envelope, "a non-negative integer")

    def key(self, sc: Scenario, dtype: str) -> str:
        """Hash naming the chunk files: the draws (not the count: a longer sweep may reuse a
        shorter one's chunks) and everything about the scenario that changes a result."""
        d = {"spreads": [self.inertia_spread, self.mass_spread], "seed": self.base_seed,
             "scenario": describe(sc), "dtype": dtype}  # fmt: skip
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A sweep's table and summary: one row per flight, columns by name (:data:`COLUMNS`:
    the draws, then every metric of :data:`quadjax.loop.metrics.TABLE`)."""

    # (count, len(COLUMNS)) float64, booleans as 0 / 1; None where the sweep did not hold
    # it (run_sweep's hold=False): its rows are then in its segment files
    table: np.ndarray | None
    summary: dict  # what summary.json holds
    spec: SweepSpec
    controller: str
    envelope: dict | None = None  # {"t": (T,), "pos_err": (K, T)} of the first K flights
    columns: tuple = COLUMNS
    segments: tuple = ()  # the segment files that hold the rows, in order, where not held

    def __len__(self) -> int:
        return self.summary["count"] if self.table is None else len(self.table)

    def blocks(self):
        """The table a block of rows at a time, in order: the held table as one block, or
        each segment file's rows (one file in memory at a time)."""
        if self.table is not None:
            yield self.table
        else:
            yield from _rows_of(self.segments)

    def column(self, name: str) -> np.ndarray:
        """One column by name (booleans as bool)."""
        if name not in self.columns:
            fail("column", name, f"one of {', '.join(self.columns)}")
        if self.table is None:
            raise ValidationError(
                f"column: this sweep of {len(self)} flights did not hold its table (hold=False); "
                "read its rows with blocks(), or the whole table with quadjax.load_sweep", "column")  # fmt: skip
        x = self.table[:, self.columns.index(name)]
        return x > 0.5 if name in _BOOL_COLUMNS else x

    @property
    def diverged(self) -> np.ndarray:
        return self.column("diverged")

    @property
    def position_rms(self) -> np.ndarray:
        """Per flight, sqrt(rms_x^2 + rms_y^2 + rms_z^2) [m] (:func:`quadjax.loop.metrics.pos_rms`)."""
        return np.asarray(self.metrics.pos_rms)

    @property
    def metrics(self) -> metrics.Metrics:
        """Every metric as a column (numpy, booleans as bool), in the in-graph
        :class:`~quadjax.loop.metrics.Metrics` the margins and limit states read."""
        return metrics.Metrics(*(self.column(n) for n in metrics.NAMES))

    def to_pandas(self):
        """The table as a pandas DataFrame (index and seed as integers, flags as bools, the
        controller as a column). Needs pandas: ``pip install 'quadjax[jupyter]'``."""
        try:
            import pandas as pd
        except ImportError:  # pragma: no cover - depends on the environment
            raise ImportError("SweepResult.to_pandas needs pandas: pip install "
                              "'quadjax[jupyter]' (or pip install pandas)") from None  # fmt: skip
        data = {}
        for name in self.columns:
            x = self.column(name)
            data[name] = x.astype(np.int64) if name in ("index", "seed") else x
        df = pd.DataFrame(data)
        df.insert(len(DRAW_COLUMNS), "controller", self.controller)
        return df


def describe(sc: Scenario) -> dict:
    """The scenario as plain JSON: number, static config, every parameter (the vehicle's and
    the reference's among them) and the reference function's name."""
    cfg = {f.name: getattr(getattr(sc.config, f.name), "value", getattr(sc.config, f.name))
           for f in dataclasses.fields(sc.config)}  # fmt: skip
    leaves = jax.tree_util.tree_flatten_with_path(sc.params)[0]
    params = {jax.tree_util.keystr(path): np.asarray(x, np.float64).tolist() for path, x in leaves}
    reference = getattr(sc.ref_fn, "__name__", repr(sc.ref_fn))
    return {"scenario": sc.number, "config": cfg, "params": params, "reference": reference}


@jit(static_argnames=("ref_fn", "config", "record", "probe_count", "stacked"),
     options=whole_loop_options)  # fmt: skip
def batch_rollout(params, gust_keys, factors, ref_fn, config, record=False, probe_count=0,
                  stacked=False):  # fmt: skip
    """The batch of flights with gust keys ``gust_keys`` (B,) and perturbation ``factors``
    (B, 4) (rows as :func:`~quadjax.analysis.sampling.sample_factors` gives them): metrics (each
    (B,)), and samples if asked (batch last: ``pos`` is (T, 3, B)), or with ``probe_count``
    the position error of the batch's first ``probe_count`` flights at every block's start
    and at the end, (T, probe_count), read inside the same compiled loop
    (:func:`quadjax.loop.closed_loop.position_error`). ``stacked``: the metrics as one array
    (len(NAMES), B) in the float dtype, booleans as 0 / 1, read back from the devices at
    once (a sweep's chunks: 40 arrays gathered one by one cost 6 ms a chunk)."""

    def probe(s, p):
        return position_error(s, p, ref_fn, config)[:probe_count]

    _, samples, m = rollout(perturb(params, factors.T), gust_keys, ref_fn, config,
                            probe=probe if probe_count else None)  # fmt: skip
    if stacked:
        dtype = jnp.result_type(float)
        m = jnp.stack([jnp.asarray(getattr(m, n), dtype) for n in metrics.NAMES])
    return (samples if record or probe_count else None), m


def metrics_table(indices, base_seed, factors, m: metrics.Metrics | np.ndarray) -> np.ndarray:
    """Rows of :data:`COLUMNS` (float64; booleans as 0 / 1), from the metrics or from their
    stacked array (:func:`batch_rollout`'s ``stacked``)."""
    cols = [np.asarray(indices), np.full(len(indices), base_seed), *np.asarray(factors).T]
    if isinstance(m, np.ndarray):
        cols += list(m)
    else:
        cols += [np.asarray(getattr(m, name)) for name in metrics.NAMES]
    return np.stack([np.asarray(c, dtype=np.float64) for c in cols], axis=1)


#: Flights per device in a CPU chunk come in multiples of this. The loops that
#: :data:`quadjax._base.compiling.CPU_COMPILER_OPTIONS` select run a vectorised body and a scalar remainder whose
#: transcendentals round differently (by about 2e-6 in float32), so a flight's result would
#: depend on its position in the chunk, and a sweep on its chunk size; padding every
#: device's share to a multiple of 64 flights keeps every flight in the vectorised body.
#: Shares of 128 flights and more then agree to the last bit whatever the chunking (128,
#: 192, 256, 512 and 1024 measured, on one device and on two; two chunkings are tested
#: equal). A share of exactly 64 compiles to other code and differs from them in the last
#: bits (15 of the 4800 numbers of a 160-flight sweep, 2e-7 relative), so a sweep of at
#: most 64 flights per device, or one chunked that finely, is not bit-equal to a larger one.
LANES = 64


#: Flights per device in a default CPU chunk where the steps' loop runs as kernels
#: dispatched one by one: each step pays the dispatch of some 270 kernels whatever the
#: batch, so a larger share amortises it, up to where a step's arrays leave the cache:
#: scenario 2 at 2048 x 10 s ran 8.5-9.5 M steps/s in 2 x 512, 7.5-10.0 in 2 x 256 and
#: 6.6-8.7 in 2 x 128 (three alternated rounds; 2 x 2048 was slower than 2 x 512).
CPU_SHARE = 512

#: ... and where the steps' loop compiles whole
#: (:data:`quadjax._base.compiling.WHOLE_LOOPS_FLAG`, the large sweeps), which calls its
#: kernels directly: a step's arrays then stay in the core's cache. At 4096 x 10 s (2
#: cores, one process, five alternated rounds; docs/performance.md#chunks) chunks of 2 x
#: 256 ran scenario 1 at 20.5-22.3 M steps/s against 17.5-18.8 in 2 x 512, and scenario 2
#: at 12.8-15.4 against 10.8-13.7; 2 x 1024 and 2 x 2048 were slower still, and 2 x 64
#: no faster. A million 1 s flights' chunks lose nothing to it.
CPU_SHARE_WHOLE = 256


def default_chunk(n_devices: int) -> int:
    """Chunk size from memory: metrics-only chunks need O(chunk) memory (a quarter of what
    is free), at most 8192 flights, and on CPU :data:`CPU_SHARE` flights a device
    (:data:`CPU_SHARE_WHOLE` where this process compiles the steps' loops whole)."""
    share = CPU_SHARE_WHOLE if whole_loops_active() else CPU_SHARE
    most = share * n_devices if jax.default_backend() == "cpu" else 8192
    size = max(n_devices, min(most, free_bytes() // 4 // _BYTES_PER_TRAJ))
    return int(size // n_devices * n_devices)


def check_chunk(chunk: int, n_devices: int) -> int:
    """A chunk size this machine can hold: at most the free memory over the conservative
    per-trajectory estimate, on every device."""
    chunk = check_count("chunk", chunk)
    most = n_devices * max(1, free_bytes() // _BYTES_PER_TRAJ)
    if chunk > most:
        fail("chunk", chunk, f"at most {most} trajectories per chunk on this machine "
             f"({free_bytes() / 2**30:.1f} GiB free, {_BYTES_PER_TRAJ // 1024} KiB per "
             "trajectory)")  # fmt: skip
    return chunk


#: Flight-steps of work per saved file of a sweep: about ten seconds of both cores. A
#: segment is a whole number of chunks, at least one; an interrupted sweep loses at most
#: one segment's work, and a million 1 s flights write eight files instead of a thousand
#: (docs/performance.md#segments).
SEGMENT_FLIGHT_STEPS = 2**27


def segment_size(chunk: int, n_steps: int) -> int:
    """Flights per saved file: the whole chunks that make up :data:`SEGMENT_FLIGHT_STEPS`."""
    return chunk * max(1, SEGMENT_FLIGHT_STEPS // (chunk * n_steps))


def run_sweep(
    sc: Scenario,
    spec: SweepSpec,
    *,
    chunk: int | None = None,
    save_every: int | None = None,
    out: Path | None = None,
    resume: bool = False,
    progress: bool = False,
    while_compiling: Callable[[], Any] | None = None,
    hold: bool = True,
) -> SweepResult:
    """Run ``spec`` on ``sc``; returns a :class:`SweepResult` (with the envelope's time
    series if ``spec.envelope``).

    With ``out``, finished chunks are saved under ``out/chunks`` (and reused with
    ``resume``), ``save_every`` flights a file (rounded up to whole chunks; by default
    :func:`segment_size`). ``while_compiling``: a task that the caller needs done after the
    chunk's compilation, run beside it (:func:`quadjax._base.compiling.compile_beside`: the sweep
    command's figures' imports, the tuning command's once its validation has compiled).

    ``hold=False`` (with ``out``, in one process): the rows are not held in memory but read
    back from the segment files, a file at a time, for the summary's statistics (exact, in
    four passes: :func:`quadjax.analysis.statistics.statistics`); the result's ``table`` is
    None and :meth:`SweepResult.blocks` reads them. Memory then stays that of one segment
    whatever the flight count (the sweep command, above :data:`HOLD_MAX_FLIGHTS`).
    """
    if not isinstance(spec, SweepSpec):
        fail("spec", spec, "a quadjax.analysis.sweep.SweepSpec")
    if not hold and (out is None or jax.process_count() > 1):
        fail("hold", hold, "True without out (the segment files hold the rows) or over "
             "several processes (the writer gathers the table)")  # fmt: skip
    mine = partition(spec.count, jax.process_index(), jax.process_count())
    cfg = sc.config.replace(record_every=0)
    chunk = _chunk_size(spec, mine, chunk)
    if save_every is None:
        segment = segment_size(chunk, cfg.n_steps)
    else:
        segment = chunk * math.ceil(check_count("save_every", save_every) / chunk)
    run = _Chunks(sc, spec, cfg, chunk, segment, while_compiling)
    t_start = time.perf_counter()
    table = run.fly(mine, None if out is None else Path(out) / CHUNKS, resume, progress, hold)
    perf = run.performance(time.perf_counter() - t_start)
    segments = () if hold else tuple(run.paths)
    if table is not None:
        if jax.process_count() > 1:
            table = _gather(table, spec.count)
        values = table[:, len(DRAW_COLUMNS) :]
    else:
        values = lambda: (rows[:, len(DRAW_COLUMNS) :] for rows in _rows_of(segments))  # noqa: E731

    summary = {
        "config": {
            **dataclasses.asdict(spec),
            "scenario": sc.number,
            "controller": cfg.controller,
            "observer_xy": cfg.observer_xy.value,
            "duration": cfg.duration,
        },  # fmt: skip
        "scenario": describe(sc),
        **statistics.statistics(values, cfg.controller),
        "seeds": {"base_seed": spec.base_seed, "indices": [0, spec.count - 1]},
        "performance": {
            k: (finite_or_none(v) if isinstance(v, float) else v) for k, v in perf.items()
        },
    }
    return SweepResult(table, summary, spec, cfg.controller, run.envelope(), segments=segments)


def _chunk_size(spec: SweepSpec, mine: range, chunk: int | None) -> int:
    """Flights per chunk: never more than this process's share (padding costs compute),
    always a whole number of LANES per device (the batch is sharded evenly, and every
    flight is computed by the vectorised body of XLA's loops: see LANES)."""
    n_dev = len(jax.local_devices())
    if chunk is not None:
        chunk = check_chunk(chunk, n_dev)
    quantum = n_dev * (LANES if jax.default_backend() == "cpu" else 1)
    chunk = min(chunk or default_chunk(n_dev), max(len(mine), 1))
    return max(quantum, math.ceil(chunk / quantum) * quantum)


class _Chunks:
    """A sweep's chunks: flown (compiled once, the first beside ``while_compiling``) or
    reused from disk, with the steady-state timing and the envelope's probes."""

    def __init__(self, sc, spec: SweepSpec, cfg, chunk: int, segment: int, while_compiling):
        self.sc, self.spec, self.cfg, self.chunk, self.segment = sc, spec, cfg, chunk, segment
        self.while_compiling = while_compiling
        self.dtype = str(jnp.result_type(float))
        self.key = spec.key(sc, self.dtype)
        mesh = device_mesh()
        self.sharding = NamedSharding(mesh, PartitionSpec("batch"))
        # on every device once, not copied there again by every chunk's call (about 70
        # leaves: 11 ms of a chunk's host time, docs/performance.md#segments)
        self.params = jax.device_put(as_arrays(sc.params), NamedSharding(mesh, PartitionSpec()))
        # the envelope's flights (the sweep's first ones) are probed inside the chunks that
        # fly them: no second rollout, no second compilation
        self.n_env = min(spec.envelope, spec.count)
        self.probe_count = min(self.n_env, chunk)
        self.env_parts: dict[int, np.ndarray] = {}  # first flight index -> (T, flights)
        self.compiled, self.compile_s = None, None
        self.steady_time, self.steady_traj = 0.0, 0
        self.t_last = None  # when the last chunk's results were read
        self.paths: list[Path] = []  # the segment files flown or reused, in order

    def fly(self, mine: range, chunk_dir: Path | None, resume: bool, progress: bool,
            hold: bool = True) -> np.ndarray | None:  # fmt: skip
        """``mine``'s table (one row per flight, in order), filled a segment at a time into
        one array: the rows are held once, never copied into a second table. Not held
        (``hold=False``): None, the rows in the segment files alone (:attr:`paths`).

        The chunks are flown one ahead: the next is launched before the last one's results
        are read, so the draws, the table and the files are made while the devices fly.
        Finished rows are saved (with ``chunk_dir``) a segment of whole chunks at a time:
        one checked file per segment."""
        bar = Progress(len(mine), progress)
        whole, segment = np.empty((len(mine) if hold else 0, len(COLUMNS))), self.segment
        for seg in range(mine.start, mine.stop, segment):
            seg_idx = np.arange(seg, min(seg + segment, mine.stop))
            path = (
                None
                if chunk_dir is None
                else chunk_dir / f"{self.key}_{seg:09d}_{len(seg_idx)}.npz"
            )
            table = None
            if resume and path is not None and path.exists():
                table = _reuse_chunk(path, self.key, seg_idx, bar.write)
                if seg < self.n_env:
                    self.env_parts.clear()  # a reused segment was not probed: flown apart
            rows = slice(seg - mine.start, seg - mine.start + len(seg_idx))
            if path is not None:
                self.paths.append(path)
            if table is not None:
                if hold:
                    whole[rows] = table
                bar.update(len(seg_idx))
                self.t_last = None  # reading files is not the steady state
                continue
            gkeys, factors = self.draw(seg_idx)  # a segment's at once: a fifth of the time
            parts = [slice(lo, lo + self.chunk) for lo in range(0, len(seg_idx), self.chunk)]
            pending = self.launch(seg_idx[parts[0]], gkeys[parts[0]], factors[parts[0]])
            flown = []
            for part in parts[1:]:
                launched = self.launch(seg_idx[part], gkeys[part], factors[part])
                flown.append(self.collect(pending, bar))
                pending = launched
            flown.append(self.collect(pending, bar))  # the segment's last, before its file
            table = np.concatenate(flown)
            if path is not None:
                files.write_checked_npz(path, self.key, table=table)
            if hold:
                whole[rows] = table
        bar.close()
        return whole if hold else None

    def draw(self, idx: np.ndarray) -> tuple:
        """The gust keys and factors of flights ``idx``, padded to whole chunks by repeating
        the last flight (one compiled shape)."""
        spec = self.spec
        padded = np.concatenate([idx, np.full(-len(idx) % self.chunk, idx[-1])])
        gkeys, _ = trajectory_keys(spec.base_seed, padded)
        factors = sample_factors(spec.base_seed, padded, spec.inertia_spread, spec.mass_spread)
        return gkeys, factors

    def launch(self, idx: np.ndarray, gkeys, factors) -> tuple:
        """Start the chunk of flights ``idx`` (its keys and factors from :meth:`draw`, a
        whole chunk's) on the devices, which JAX does asynchronously: what :meth:`collect`
        needs to read its table."""
        gkeys = jax.device_put(gkeys, self.sharding)
        f_dev = jax.device_put(np.asarray(factors, self.dtype), self.sharding)
        if self.compiled is None:
            t0 = time.perf_counter()
            lowered = batch_rollout.lower(self.params, gkeys, f_dev, self.sc.ref_fn, self.cfg,
                                          probe_count=self.probe_count, stacked=True)  # fmt: skip
            self.compiled = compile_beside(lowered, self.while_compiling)
            self.compile_s = time.perf_counter() - t0
        if self.t_last is None:  # the steady state starts with the first chunk after compiling
            self.t_last = time.perf_counter()
        return idx, factors, self.compiled(self.params, gkeys, f_dev)

    def collect(self, launched: tuple, bar: Progress) -> np.ndarray:
        """A launched chunk's table, once its devices are done; the steady-state clock
        counts the time since the previous chunk's results."""
        idx, factors, (probed, m) = launched
        start = int(idx[0])
        m = np.asarray(m)[:, : len(idx)]
        if start < self.n_env:
            self.env_parts[start] = np.asarray(probed)[:, : min(self.n_env - start, len(idx))]
        now = time.perf_counter()
        assert self.t_last is not None  # set by the launch of this chunk or an earlier one
        dt_run, self.t_last = now - self.t_last, now
        self.steady_time += dt_run
        self.steady_traj += self.chunk
        bar.update(len(idx), self.chunk / dt_run)
        return metrics_table(idx, self.spec.base_seed, factors[: len(idx)], m)

    def performance(self, wall: float) -> dict:
        steady_traj, steady_time, compile_s = self.steady_traj, self.steady_time, self.compile_s
        if jax.process_count() > 1:
            # every process's steady-state work and time: the group's rate is their total
            # work over the slowest process's time
            each = np.asarray(multihost_utils.process_allgather(
                np.asarray([steady_traj, steady_time, compile_s or 0.0]), tiled=False))  # fmt: skip
            steady_traj, steady_time = int(each[:, 0].sum()), float(each[:, 1].max())
            compile_s = float(each[:, 2].max())
        rate = (steady_traj * self.cfg.n_steps / steady_time) if steady_time else None
        return {"traj_steps_per_s": rate, "compile_s": compile_s, "wall_s": wall,
                "chunk": self.chunk, "devices": [str(d) for d in jax.local_devices()],
                "process_count": jax.process_count(), "jax_version": jax.__version__,
                "dtype": self.dtype,
                "whole_loops": whole_loops_active()}  # how the chunk was compiled  # fmt: skip

    def envelope(self) -> dict | None:
        if not self.n_env:
            return None
        if sum(p.shape[1] for p in self.env_parts.values()) == self.n_env:
            err = np.concatenate([self.env_parts[k] for k in sorted(self.env_parts)], axis=1).T
            return {"t": _probe_times(self.cfg), "pos_err": err}
        # its chunk was reused from disk, or flown by another process
        return envelope_series(self.sc, self.params, self.spec)


def _rows_of(paths):
    """The rows of segment files, a file at a time (this sweep's own: written or checked
    by it, so not checked again at every pass)."""
    for path in paths:
        with np.load(path) as z:
            yield np.asarray(z["table"])


def _reuse_chunk(path: Path, key: str, idx: np.ndarray, note) -> np.ndarray | None:
    """A finished chunk's table, verified (checksum, spec, rows); None if it cannot be
    trusted, after setting the file aside and saying so in one line (``note``)."""
    try:
        table = files.read_checked_npz(path, key).get("table")
        if table is None or table.shape != (len(idx), len(COLUMNS)):
            raise files.DamagedFile(path, "its table has the wrong shape")
        if not np.array_equal(table[:, 0], idx):
            raise files.DamagedFile(path, "its rows are other trajectories")
        return table
    except files.DamagedFile as e:
        aside = files.set_aside(path)
        note(
            f"quadjax: chunk {path} is damaged ({e.reason}); set aside as {aside.name} and "
            "computed again"
        )
        return None


def _gather(table: np.ndarray, count: int) -> np.ndarray:
    """Every process's rows, in index order, on every process (CPU collectives). The shares
    differ by at most one row: each is padded to the largest, gathered, and cut back."""
    n_proc = jax.process_count()
    size = math.ceil(count / n_proc)
    padded = np.full((size, table.shape[1]), np.nan)
    padded[: len(table)] = table
    every = np.asarray(multihost_utils.process_allgather(padded, tiled=True))
    shares = [len(partition(count, p, n_proc)) for p in range(n_proc)]
    return np.concatenate([every[p * size : p * size + n] for p, n in enumerate(shares)])


def _probe_times(cfg) -> np.ndarray:
    """The instants [s] of a probed rollout's values: every block's start, and the end."""
    block = block_length(cfg)
    return np.append(np.arange(cfg.n_steps // block) * block, cfg.n_steps) * cfg.dt


def envelope_series(sc, params, spec: SweepSpec):
    """Time series (t, position-error norm), one value per block of steps, of the first
    ``spec.envelope`` trajectories, flown apart (the sweep probes them inside its own chunks
    when it flies them; this serves a resumed sweep whose first chunk was reused)."""
    idx = np.arange(min(spec.envelope, spec.count))
    gkeys, _ = trajectory_keys(spec.base_seed, idx)
    factors = sample_factors(spec.base_seed, idx, spec.inertia_spread, spec.mass_spread)
    cfg = sc.config.replace(record_every=0)
    err, _ = batch_rollout(params, gkeys, jnp.asarray(factors, jnp.result_type(float)),
                           sc.ref_fn, cfg, probe_count=len(idx))  # fmt: skip
    return {"t": _probe_times(cfg), "pos_err": np.asarray(err).T}
