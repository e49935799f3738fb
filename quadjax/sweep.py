r"""Monte-Carlo robustness sweeps: many gust seeds and inertia (and mass) perturbations of a
scenario, in jit-compiled chunks sharded over every local device.

Sampling: trajectory ``i`` of a sweep with base seed ``BASE`` uses the key
``fold_in(key(BASE), i)`` alone: ``fold_in(., 0)`` is its gust key, ``fold_in(., 1)`` draws
four uniforms ``r`` whose first three give the inertia factors ``1 + F (2 r - 1)`` and whose
last gives the mass factor (with its own spread). A trajectory's result therefore does not
depend on the sweep's size, the chunk size, the number of devices or of hosts.

Execution: each chunk is one ``jit(vmap(rollout))`` with the batch axis sharded over a 1-D
device mesh (``jax.sharding``). On a CPU-only machine the CLI exposes every core as a
device (``--xla_force_host_platform_device_count``) unless the user set ``XLA_FLAGS`` or
``JAX_PLATFORMS``. Metrics are computed in the graph, so memory is O(chunk), not
O(chunk x steps). Finished chunks are saved under ``DIR/chunks/``; ``resume=True`` reuses
them, which gives exactly the results of an uninterrupted run.

Multi-host: start every process with ``jax.distributed.initialize(...)`` and call
:func:`run_sweep` in each; process ``p`` of ``P`` takes the contiguous share
:func:`partition` ``(count, p, P)`` of the trajectories, and the metrics are gathered with
``multihost_utils.process_allgather`` so that every process holds (and process 0 writes)
the whole table.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from quadjax import io
from quadjax.battery import DATASHEET_FIELDS
from quadjax.params import BatteryExtraction, ObserverXY, Params, as_arrays
from quadjax.scenarios import Scenario
from quadjax.simulate import rollout

METRIC_COLUMNS = (
    "index", "seed", "inertia_x", "inertia_y", "inertia_z", "mass", "rms_x", "rms_y", "rms_z",
    "rms_yaw", "max_pos_err", "max_roll_deg", "max_pitch_deg", "energy_j", "soc_final",
    "mean_power_w", "tracking_cost", "endurance_min", "diverged",
)  # fmt: skip
STAT_COLUMNS = METRIC_COLUMNS[2:-1]
_BYTES_PER_TRAJ = 64 * 1024  # conservative device memory per trajectory in a chunk


def partition(count: int, process_index: int, process_count: int) -> range:
    """The contiguous share of ``range(count)`` that process ``process_index`` computes."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    base, extra = divmod(count, process_count)
    start = process_index * base + min(process_index, extra)
    return range(start, start + base + (process_index < extra))


def trajectory_keys(base_seed: int, indices):
    """(gust key, factor key) of each trajectory index: a pure function of (BASE, i)."""
    root = jax.random.key(base_seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(indices, jnp.uint32))
    return jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys), jax.vmap(
        lambda k: jax.random.fold_in(k, 1)
    )(keys)


def sample_factors(base_seed: int, indices, inertia_spread: float, mass_spread: float = 0.0):
    """Perturbation factors (n, 4): inertia x, y, z and mass, from (BASE, i) alone."""
    _, fkeys = trajectory_keys(base_seed, indices)
    r = jax.vmap(lambda k: jax.random.uniform(k, (4,), jnp.float32))(fkeys)
    spread = jnp.asarray([inertia_spread] * 3 + [mass_spread], jnp.float32)
    return np.asarray(1.0 + spread * (2.0 * r - 1.0), dtype=np.float64)


def perturb(params: Params, factors) -> Params:
    """Plant parameters scaled by one row of factors (the controller keeps the nominal)."""
    p = params.plant
    plant = p._replace(
        ix=p.ix * factors[0], iy=p.iy * factors[1], iz=p.iz * factors[2], m=p.m * factors[3]
    )
    return params._replace(plant=plant)


def _mesh():
    return Mesh(np.asarray(jax.local_devices()), ("batch",))


@functools.partial(jax.jit, static_argnames=("ref_fn", "config", "record"))
def batch_rollout(params, gust_keys, factors, ref_fn, config, record=False):
    """``vmap`` of :func:`rollout` over (gust key, factors): metrics, and samples if asked."""

    def one(k, f):
        _, samples, metrics = rollout(perturb(params, f), k, ref_fn, config)
        return (samples if record else None), metrics

    return jax.vmap(one)(gust_keys, factors)


def _metrics_table(indices, base_seed, factors, m) -> np.ndarray:
    m = jax.tree_util.tree_map(np.asarray, m)
    cols = [
        np.asarray(indices), np.full(len(indices), base_seed), factors[:, 0], factors[:, 1],
        factors[:, 2], factors[:, 3], m.rms[:, 0], m.rms[:, 1], m.rms[:, 2], m.rms[:, 3],
        m.max_pos_err, np.degrees(m.max_roll), np.degrees(m.max_pitch), m.energy, m.soc_final,
        m.mean_power_window, m.tracking_cost, m.endurance_min, m.diverged.astype(float),
    ]  # fmt: skip
    return np.stack([np.asarray(c, dtype=np.float64) for c in cols], axis=1)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What a sweep computes; its hash names the chunk files that ``--resume`` may reuse."""

    scenario: int
    count: int
    inertia_spread: float
    mass_spread: float
    duration: float
    base_seed: int
    gains: dict
    dtype: str
    observer_xy: str = "virtual"
    battery: dict = dataclasses.field(default_factory=dict)  # the cell datasheet and pack
    battery_extraction: str = "matlab"
    voltage_sag: bool = False

    def key(self) -> str:
        d = dataclasses.asdict(self)
        d.pop("count")  # a longer sweep may reuse a shorter one's chunks
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def default_chunk(n_devices: int) -> int:
    """Chunk size from memory: metrics-only chunks need O(chunk) memory."""
    try:
        stats = jax.local_devices()[0].memory_stats() or {}
        free = stats.get("bytes_limit", 0) - stats.get("bytes_in_use", 0)
    except Exception:  # noqa: BLE001 - CPU devices report nothing
        free = 0
    if free <= 0:
        import os

        free = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES") // 4
    size = max(n_devices, min(8192, free // _BYTES_PER_TRAJ))
    return int(size // n_devices * n_devices)


class _Progress:
    def __init__(self, total, enabled):
        self.total, self.done, self.enabled, self.t0 = total, 0, enabled, time.perf_counter()

    def update(self, n, rate=None):
        self.done += n
        if self.enabled:
            frac = self.done / self.total
            bar = "#" * int(30 * frac)
            rate_s = f", {rate:.0f} traj/s" if rate else ""
            sys.stderr.write(f"\r  [{bar:<30}] {self.done}/{self.total}{rate_s}   ")
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def run_sweep(
    sc: Scenario,
    count: int,
    inertia_spread: float,
    mass_spread: float = 0.0,
    base_seed: int = 0,
    chunk: int | None = None,
    out: Path | None = None,
    resume: bool = False,
    envelope: int = 0,
    progress: bool = False,
    gains_dict: dict | None = None,
) -> dict:
    """Run a sweep; returns ``{"table": (count, len(METRIC_COLUMNS)), "summary": dict, ...}``.

    With ``out``, finished chunks are saved under ``out/chunks`` as they complete (and reused
    with ``resume``). ``envelope > 0`` also records the decimated time series of the first
    ``envelope`` trajectories (``result["envelope"]``).
    """
    from quadjax.validation import check_count, check_range, check_seed

    count = check_count("seeds", count)
    check_range("inertia_spread", inertia_spread, 0.0, 1.0)
    check_range("mass_spread", mass_spread, 0.0, 1.0)
    base_seed = check_seed(base_seed, "seed")
    n_dev = len(jax.local_devices())
    if chunk is not None:
        chunk = check_count("chunk", chunk)
    mine = partition(count, jax.process_index(), jax.process_count())
    # never larger than this process's share (padding costs compute), always a multiple of
    # the device count (the batch is sharded evenly)
    chunk = min(chunk or default_chunk(n_dev), max(len(mine), 1))
    chunk = max(n_dev, math.ceil(chunk / n_dev) * n_dev)
    cfg = sc.config.replace(record_every=0)
    params = as_arrays(sc.params)
    dtype = str(jnp.result_type(float))
    spec = SweepSpec(sc.number, count, float(inertia_spread), float(mass_spread),
                     float(cfg.duration), base_seed, gains_dict or {}, dtype,
                     ObserverXY(cfg.observer_xy).value,
                     {f: float(getattr(sc.params.battery, f)) for f in DATASHEET_FIELDS},
                     BatteryExtraction(cfg.battery_extraction).value, bool(cfg.voltage_sag))  # fmt: skip

    sharding = NamedSharding(_mesh(), PartitionSpec("batch"))
    chunk_dir = None if out is None else Path(out) / "chunks"
    bar = _Progress(len(mine), progress)
    tables, compile_s, steady_time, steady_traj = [], None, 0.0, 0
    t_start = time.perf_counter()
    for start in range(mine.start, mine.stop, chunk):
        idx = np.arange(start, min(start + chunk, mine.stop))
        path = None if chunk_dir is None else chunk_dir / f"{spec.key()}_{start:09d}_{len(idx)}.npz"
        if resume and path is not None and path.exists():
            tables.append(np.load(path)["table"])
            bar.update(len(idx))
            continue
        # keep one compiled shape: pad a short last chunk by repeating its last trajectory
        idx_run = np.concatenate([idx, np.full(chunk - len(idx), idx[-1])])
        gkeys, _ = trajectory_keys(base_seed, idx_run)
        factors = sample_factors(base_seed, idx_run, inertia_spread, mass_spread)
        gkeys = jax.device_put(gkeys, sharding)
        f_dev = jax.device_put(jnp.asarray(factors, dtype), sharding)
        t0 = time.perf_counter()
        if compile_s is None:
            lowered = batch_rollout.lower(params, gkeys, f_dev, sc.ref_fn, cfg)
            compiled = lowered.compile()
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
        _, m = compiled(params, gkeys, f_dev)
        m = jax.block_until_ready(m)
        dt_run = time.perf_counter() - t0
        steady_time += dt_run
        steady_traj += len(idx_run)
        table = _metrics_table(idx, base_seed, factors[: len(idx)],
                               jax.tree_util.tree_map(lambda x: np.asarray(x)[: len(idx)], m))  # fmt: skip
        if path is not None:
            io.write_npz(path, table=table)
        tables.append(table)
        bar.update(len(idx), len(idx_run) / dt_run)
    bar.close()
    wall = time.perf_counter() - t_start
    table = np.concatenate(tables) if tables else np.zeros((0, len(METRIC_COLUMNS)))
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        table = np.asarray(multihost_utils.process_allgather(table, tiled=True))
    perf = {
        "traj_steps_per_s": (steady_traj * cfg.n_steps / steady_time) if steady_time else None,
        "compile_s": compile_s,
        "wall_s": wall,
        "chunk": chunk,
        "devices": [str(d) for d in jax.local_devices()],
        "process_count": jax.process_count(),
        "jax_version": jax.__version__,
        "dtype": dtype,
    }
    result = {"table": table, "summary": summarise(table, spec, perf), "spec": spec}
    if envelope:
        result["envelope"] = envelope_series(sc, params, base_seed, min(envelope, count),
                                             inertia_spread, mass_spread)  # fmt: skip
    return result


def envelope_series(sc, params, base_seed, k, inertia_spread, mass_spread):
    """Decimated time series (t, position-error norm) of the first ``k`` trajectories."""
    idx = np.arange(k)
    gkeys, _ = trajectory_keys(base_seed, idx)
    factors = sample_factors(base_seed, idx, inertia_spread, mass_spread)
    cfg = sc.config.replace(record_every=max(1, int(round(0.05 / sc.config.dt))))
    s, _ = batch_rollout(params, gkeys, jnp.asarray(factors, jnp.result_type(float)), sc.ref_fn,
                         cfg, record=True)  # fmt: skip
    err = np.linalg.norm(np.asarray(s.pos) - np.asarray(s.pos_ref), axis=-1)
    return {"t": np.asarray(s.t[0]), "pos_err": err}


def summarise(table: np.ndarray, spec: SweepSpec, perf: dict) -> dict:
    """Configuration, counts and per-metric statistics over the non-diverged trajectories."""
    col = {c: i for i, c in enumerate(METRIC_COLUMNS)}
    diverged = table[:, col["diverged"]] > 0.5 if len(table) else np.zeros(0, bool)
    ok = table[~diverged]
    stats = {}
    for name in STAT_COLUMNS:
        v = ok[:, col[name]]
        v = v[np.isfinite(v)]
        if len(v) == 0:
            stats[name] = None
            continue
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        stats[name] = {"mean": float(v.mean()), "std": float(v.std()), "p5": float(p5),
                       "p50": float(p50), "p95": float(p95), "max": float(v.max())}  # fmt: skip
    clean = lambda x: x if x is None or math.isfinite(x) else None  # noqa: E731
    return {
        "config": dataclasses.asdict(spec),
        "seeds": {"base_seed": spec.base_seed, "indices": [0, spec.count - 1]},
        "count": int(len(table)),
        "diverged": int(diverged.sum()),
        "metrics": stats,
        "performance": {k: (clean(v) if isinstance(v, float) else v) for k, v in perf.items()},
    }


def write_results(out: Path, result: dict):
    """metrics.csv, summary.json and the figures, each written atomically."""
    from quadjax.plotting import sweep_figures

    table = result["table"]
    rows = [[int(r[0]), int(r[1]), *(f"{x:.9g}" for x in r[2:-1]), int(r[-1])] for r in table]
    io.write_csv(out / "metrics.csv", METRIC_COLUMNS, rows)
    io.write_json(out / "summary.json", result["summary"])
    if "envelope" in result:
        env = result["envelope"]
        io.write_npz(out / "envelope.npz", **env)
    for name, fig in sweep_figures(table, METRIC_COLUMNS, result.get("envelope")).items():
        io.save_figure(fig, out / f"{name}.png")
