"""Sweeps: sampling invariances, device invariance, batch = single run, divergence
isolation, resume, and the multi-host partition."""

import csv
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
import quadjax.loop.metrics
from quadjax._base import compiling, sharding
from quadjax.analysis import sampling, sweep
from quadjax.analysis.sweep import SweepSpec
from quadjax.loop.closed_loop import block_length, rollout_jit
from quadjax.params import as_arrays

DURATION = 0.6


@pytest.fixture(scope="module")
def sc2():
    return quadjax.build(2, duration=DURATION)


@pytest.fixture(scope="module")
def base(sc2):
    return sweep.run_sweep(sc2, SweepSpec(12, 0.4, base_seed=3), chunk=4).table


def test_prefix_and_chunk_invariance(sc2, base):
    prefix = sweep.run_sweep(sc2, SweepSpec(5, 0.4, base_seed=3), chunk=4).table
    np.testing.assert_allclose(prefix, base[:5], rtol=1e-6)
    other_chunk = sweep.run_sweep(sc2, SweepSpec(12, 0.4, base_seed=3), chunk=6).table
    np.testing.assert_allclose(other_chunk, base, rtol=1e-6)


@pytest.mark.optimized  # exact bits of the users' program
def test_chunk_size_does_not_change_a_single_bit():
    """Every flight is computed by the vectorised body of XLA's loops (sweep.LANES), so two
    chunkings of the same sweep whose device shares are 128 flights or more (192 and 128
    here) agree exactly."""
    sc = quadjax.build(2, duration=0.1)
    one = sweep.run_sweep(sc, SweepSpec(160, 0.4, base_seed=9), chunk=256).table
    two = sweep.run_sweep(sc, SweepSpec(160, 0.4, base_seed=9), chunk=128).table
    np.testing.assert_array_equal(one, two)


def test_the_default_chunk_is_smaller_where_the_steps_loop_compiles_whole(monkeypatch):
    """A default CPU chunk holds CPU_SHARE flights a device, CPU_SHARE_WHOLE where this
    process compiles the steps' loops whole (the large sweeps' flag), and never more than a
    quarter of the free memory holds."""
    monkeypatch.setattr(sweep, "free_bytes", lambda: 2**40)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert sweep.default_chunk(2) == 2 * sweep.CPU_SHARE
    monkeypatch.setenv("XLA_FLAGS", compiling.WHOLE_LOOPS_FLAG)
    assert sweep.default_chunk(2) == 2 * sweep.CPU_SHARE_WHOLE < 2 * sweep.CPU_SHARE
    monkeypatch.setattr(sweep, "free_bytes", lambda: 4 * 101 * sweep._BYTES_PER_TRAJ)
    assert sweep.default_chunk(2) == 100


def test_factors_cover_the_spread():
    f = sampling.sample_factors(0, np.arange(4000), 0.4)
    assert f[:, :3].min() >= 0.6 and f[:, :3].max() <= 1.4
    assert f[:, :3].min() < 0.61 and f[:, :3].max() > 1.39
    np.testing.assert_allclose(f[:, 3], 1.0)
    np.testing.assert_allclose(f[:, :3].mean(axis=0), 1.0, atol=0.02)


def test_draws_are_their_definition_whatever_the_batch():
    """Trajectory i's keys and factors are fold_in(key(BASE), i) and, from its factor key,
    1 + F (2 r - 1) with four float32 uniforms r, computed one trajectory at a time here
    by jax.random; the batched draws (hashed in NumPy) give the same bits for any set of
    indices and seeds, and in jax.random's other counter layout."""
    idx = np.array([0, 5, 17, 2**31 + 3, 2**32 - 1])
    for seed in (0, 42, 2**31 - 1):
        _draws_are_jax_randoms(seed, idx)
    with jax.threefry_partitionable(False):  # the other counter layout: jax.random's own
        _draws_are_jax_randoms(42, idx)


def _draws_are_jax_randoms(seed, idx):
    gk, fk = sampling.trajectory_keys(seed, idx)
    f = sampling.sample_factors(seed, idx, 0.4, 0.1)
    for j, i in enumerate(idx):
        k = jax.random.fold_in(jax.random.key(seed), int(i))
        for got, stream in ((gk[j], 0), (fk[j], 1)):
            want_key = jax.random.key_data(jax.random.fold_in(k, stream))
            assert jax.random.key_data(got).tolist() == want_key.tolist()
        r = np.asarray(jax.random.uniform(jax.random.fold_in(k, 1), (4,), jnp.float32))
        want = np.float32(1.0) + np.float32([0.4, 0.4, 0.4, 0.1]) * (2 * r - np.float32(1.0))
        np.testing.assert_array_equal(f[j], want.astype(np.float64))
        np.testing.assert_array_equal(sampling.sample_factors(seed, [i], 0.4, 0.1)[0], f[j])


def test_batched_trajectory_equals_single_simulate(sc2, base):
    i = 7
    gk, _ = sampling.trajectory_keys(3, [i])
    f = sampling.sample_factors(3, [i], 0.4)[0]
    np.testing.assert_allclose(base[i, 2:6], f, rtol=1e-7)
    params = sampling.perturb(as_arrays(sc2.params), jnp.asarray(f, jnp.float32))
    _, _, m = rollout_jit(params, gk[0], sc2.ref_fn, sc2.config.replace(record_every=0))
    col = {c: k for k, c in enumerate(sweep.COLUMNS)}
    np.testing.assert_allclose(
        base[i, col["rms_x"] : col["rms_yaw"] + 1], np.asarray(m.rms), rtol=1e-4
    )
    np.testing.assert_allclose(base[i, col["energy_j"]], float(m.energy_j), rtol=1e-5)


def test_one_device_equals_two_forced_cpu_devices(base, tmp_path):
    code = f"""
import json, sys, numpy as np, jax, quadjax
from quadjax.analysis import sampling
from quadjax.analysis import sweep
from quadjax.analysis.sweep import SweepSpec
assert len(jax.devices()) == 2, jax.devices()
t = sweep.run_sweep(quadjax.build(2, duration={DURATION}), SweepSpec(12, 0.4, base_seed=3), chunk=4).table
np.save(sys.argv[1], t)
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env.pop("JAX_PLATFORMS", None)
    out = tmp_path / "two.npy"
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, env=env, timeout=600)
    np.testing.assert_allclose(np.load(out), base, rtol=1e-4)


def test_divergence_is_isolated_and_the_summary_stays_finite(tmp_path):
    sc = quadjax.build(1, duration=1.5)
    r = sweep.run_sweep(sc, SweepSpec(16, 0.99, base_seed=0), chunk=8)
    t, s = r.table, r.summary
    div = t[:, -1] > 0.5
    assert 0 < div.sum() < len(t), div.sum()
    # every entry finite, except the endurance of a diverged flight, which is undefined
    end = sweep.COLUMNS.index("endurance_min")
    assert np.all(np.isfinite(np.delete(t, end, axis=1)))
    assert np.all(np.isfinite(t[~div, end])) and np.all(np.isnan(t[div, end]))
    # as reported (metrics.csv), a diverged flight's tracking errors are nan, never the
    # 0 m of a flight frozen before it flew
    from quadjax.app import reports

    reports.write_sweep(tmp_path, r)
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    for row, d in zip(rows, div, strict=True):
        for n in quadjax.loop.metrics.ERRORS:
            assert np.isnan(float(row[n])) == d, (n, row[n])
    json.dumps(s, allow_nan=False)  # only finite numbers
    # the healthy trajectories match the same trajectories run without the diverging ones
    healthy = np.where(~div)[0][:3]
    gk, _ = sampling.trajectory_keys(0, healthy)
    fac = sampling.sample_factors(0, healthy, 0.99)
    _, m = sweep.batch_rollout(
        as_arrays(sc.params),
        gk,
        jnp.asarray(fac, jnp.float32),
        sc.ref_fn,
        sc.config.replace(record_every=0),
    )
    np.testing.assert_allclose(
        np.asarray(m.energy_j), t[healthy, sweep.COLUMNS.index("energy_j")], rtol=1e-5
    )


@pytest.mark.parametrize("chunks_a_file, files", [(1, 3), (2, 2)])
def test_resume_gives_the_uninterrupted_result(sc2, base, tmp_path, monkeypatch,
                                               chunks_a_file, files):  # fmt: skip
    monkeypatch.setattr(sweep, "LANES", 1)  # chunks of 4 flights (2 per device)
    steps = sc2.config.n_steps  # a file holds one chunk, or two (the last one chunk)
    monkeypatch.setattr(sweep, "SEGMENT_FLIGHT_STEPS", chunks_a_file * 4 * steps)
    full = sweep.run_sweep(sc2, SweepSpec(12, 0.4, base_seed=3), chunk=4, out=tmp_path).table
    chunks = sorted((tmp_path / "chunks").glob("*.npz"))
    assert len(chunks) == files
    chunks[1].unlink()  # as if interrupted after the first file and the last
    resumed = sweep.run_sweep(
        sc2, SweepSpec(12, 0.4, base_seed=3), chunk=4, out=tmp_path, resume=True
    ).table
    np.testing.assert_array_equal(resumed, full)
    # without the padding to LANES a flight's position in its chunk rounds differently
    np.testing.assert_allclose(full, base, rtol=1e-5)


@pytest.mark.parametrize("count,procs", [(10, 3), (7, 7), (3, 5), (1000, 4)])
def test_partition_covers_every_trajectory_once(count, procs):
    parts = [sharding.partition(count, p, procs) for p in range(procs)]
    flat = [i for r in parts for i in r]
    assert flat == list(range(count))
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_cli_sweep_writes_the_contract(tmp_path, monkeypatch, capsys):
    from quadjax.app import reports
    from quadjax.app.cli import main

    out = tmp_path / "sw"
    args = [
        "sweep",
        "--scenario",
        "1",
        "--seeds",
        "6",
        "--inertia-spread",
        "0.4",
        "--duration",
        "0.5",
        "--chunk",
        "4",
        "--envelope",
        "2",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for c in (
        "index",
        "seed",
        "inertia_x",
        "inertia_y",
        "inertia_z",
        "rms_x",
        "rms_y",
        "rms_z",
        "rms_yaw",
        "max_pos_err",
        "max_roll_deg",
        "max_pitch_deg",
        "energy_j",
        "soc_final",
        "diverged",
    ):
        assert c in header
    s = json.loads((out / "summary.json").read_text())
    assert s["count"] == 6 and s["performance"]["traj_steps_per_s"] > 0
    assert s["config"]["observer_xy"] == "virtual"  # which observer form ran
    # one table of metrics: the same names in metrics.csv, summary.json and Flight.summary()
    names = set(header) - {"index", "seed", "inertia_x", "inertia_y", "inertia_z", "mass"}
    flight = quadjax.simulate(1, duration=0.5)
    expected = set(quadjax.loop.metrics.NAMES) | set(quadjax.loop.metrics.LABELS)
    assert names == set(s["metrics"]) == set(flight.summary()) == expected
    assert (out / "distributions.png").exists() and (out / "envelope.png").exists()
    before = (out / "metrics.csv").read_bytes()
    assert main(args) == 2  # refuses a full --out
    assert (out / "metrics.csv").read_bytes() == before
    # above a size (here 5 rows) the csv is written only when asked; table.npz names its
    # columns and load_sweep reads it alone; asked, the csv is the one written by default
    monkeypatch.setattr(reports, "CSV_MAX_ROWS", 5)
    quiet = tmp_path / "quiet"
    assert main([*args[:-1], str(quiet)]) == 0
    assert not (quiet / "metrics.csv").exists() and "no metrics.csv" in capsys.readouterr().out
    with np.load(quiet / "table.npz") as z:
        assert tuple(z["columns"]) == sweep.COLUMNS and len(z["table"]) == 6
    np.testing.assert_array_equal(reports.load_sweep(quiet).table, reports.load_sweep(out).table)
    asked = tmp_path / "asked"
    assert main([*args[:-1], str(asked), "--csv", "yes"]) == 0
    assert (asked / "metrics.csv").read_bytes() == before
    # above HOLD_MAX_FLIGHTS the command holds no table: its rows come back from its
    # segment files (here three, of 64, 64 and 22 flights), and every file it writes is the
    # held run's: the table to the bit, the csv byte for byte, the summary's counts and
    # percentiles exactly and its moments to rounding
    more = [
        *args[:-2],
        "--seeds",
        "150",
        "--chunk",
        "64",
        "--save-every",
        "64",
        "--csv",
        "yes",
        "--out",
    ]
    held, streamed = tmp_path / "held", tmp_path / "streamed"
    assert main([*more, str(held)]) == 0
    monkeypatch.setattr(sweep, "HOLD_MAX_FLIGHTS", 149)
    results, run = [], sweep.run_sweep
    monkeypatch.setattr(
        sweep, "run_sweep", lambda *a, **k: results.append(run(*a, **k)) or results[-1]
    )
    assert main([*more, str(streamed)]) == 0
    assert results[0].table is None and len(results[0]) == 150  # the rows were not held
    assert len(list((streamed / sweep.CHUNKS).glob("*.npz"))) == 3
    assert (streamed / "metrics.csv").read_bytes() == (held / "metrics.csv").read_bytes()
    np.testing.assert_array_equal(reports.load_sweep(streamed).table,
                                  reports.load_sweep(held).table)  # fmt: skip
    held_s = json.loads((held / "summary.json").read_text())["metrics"]
    streamed_s = json.loads((streamed / "summary.json").read_text())["metrics"]
    assert held_s.keys() == streamed_s.keys()
    for name, held_m in held_s.items():
        if not isinstance(held_m, dict):
            assert streamed_s[name] == held_m
            continue
        for k, v in held_m.items():
            w = streamed_s[name][k]
            assert w == (pytest.approx(v, rel=1e-12, abs=1e-300) if k in ("mean", "std") else v), (
                name,
                k,
            )
    for fig in ("distributions.png", "envelope.png", "endurance.png"):
        assert (streamed / fig).exists() == (held / fig).exists(), fig


def test_inertia_sweep_of_scenario2_keeps_every_flight_with_the_paper_observer():
    """+-40 % inertia, 32 flights of 10 s under gusts: the paper's observer form (docs/modelling.md §3)
    loses none; the thrust reading of the x, y channels flips some of the same draws
    (that option really is the old form)."""
    sc = quadjax.build(2, duration=10.0)
    col = sweep.COLUMNS.index("diverged")
    paper = sweep.run_sweep(sc, SweepSpec(32, 0.4, base_seed=11)).table
    assert paper[:, col].sum() == 0, paper[paper[:, col] > 0.5, 2:5]
    # upright: far from the flip (the 1000-flight sweep's worst gust draws reach 35 deg)
    assert paper[:, sweep.COLUMNS.index("max_pitch_deg")].max() < 45
    thrust_sc = sc.replace(config=sc.config.replace(observer_xy="thrust"))
    thrust = sweep.run_sweep(thrust_sc, SweepSpec(32, 0.4, base_seed=11)).table
    assert thrust[:, col].sum() >= 1
    np.testing.assert_array_equal(paper[:, 2:6], thrust[:, 2:6])  # the same draws


@pytest.mark.slow  # two subprocesses joined by jax.distributed; the two-device test is the default check
@pytest.mark.optimized
def test_two_local_processes_give_the_one_process_table(tmp_path):
    """--processes 2: two processes joined by jax.distributed (CPU collectives), each with
    its share of an odd count, gather the same metrics.csv as one process."""
    args = ["sweep", "--scenario", "2", "--duration", "0.3", "--seeds", "7", "--envelope", "0"]
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    tables = {}
    for n in (1, 2):
        out = tmp_path / f"p{n}"
        r = subprocess.run([sys.executable, "-m", "quadjax", *args, "--processes", str(n),
                            "--out", str(out)], env=env, capture_output=True, text=True,
                           timeout=600)  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]
        rows = (out / "metrics.csv").read_text().splitlines()
        header = rows[0].split(",")
        tables[n] = np.array([[float(v) if v not in ("afbc",) else 0.0 for v in row.split(",")]
                              for row in rows[1:]])  # fmt: skip
        summary = json.loads((out / "summary.json").read_text())
        assert summary["performance"]["process_count"] == n
    assert tables[1].shape == (7, len(header))
    np.testing.assert_allclose(tables[2], tables[1], rtol=1e-6, equal_nan=True)


def test_envelope_is_probed_inside_the_chunk_and_equals_a_recorded_flight(sc2):
    """The envelope's flights are read inside the sweep's own compiled chunk (block starts
    and the end); their position errors are those of the same flights recorded sample by
    sample, and flown apart (what a resumed sweep whose first chunk was reused does)."""
    spec = SweepSpec(5, 0.4, base_seed=3, envelope=3)
    r = sweep.run_sweep(sc2, spec, chunk=4)
    env = r.envelope
    block = block_length(sc2.config.replace(record_every=0))
    cfg = sc2.config.replace(record_every=block)
    keys, _ = sampling.trajectory_keys(3, np.arange(3))
    fac = sampling.sample_factors(3, np.arange(3), 0.4)
    s, _ = sweep.batch_rollout(as_arrays(sc2.params), keys, jnp.asarray(fac, jnp.float32),
                               sc2.ref_fn, cfg, record=True)  # fmt: skip
    err = np.linalg.norm(np.asarray(s.pos) - np.asarray(s.pos_ref), axis=1).T
    np.testing.assert_allclose(env["t"], np.asarray(s.t), atol=1e-6)
    np.testing.assert_allclose(env["pos_err"], err, rtol=1e-5, atol=1e-6)
    apart = sweep.envelope_series(sc2, as_arrays(sc2.params), spec)
    np.testing.assert_allclose(apart["pos_err"], env["pos_err"], rtol=1e-5, atol=1e-6)


def test_sweep_figures_fixed_margins_keep_every_label_on_the_canvas():
    """The sweep's figures have fixed margins, not tight_layout: every axes' ticks, labels
    and title stay inside the figure, down to five-digit histogram counts (200,000
    flights) and a log axis."""
    import matplotlib.pyplot as plt

    from quadjax.app import plotting

    rng = np.random.default_rng(0)
    table = rng.lognormal(-2.0, 0.5, (200_000, len(sweep.COLUMNS)))
    table[:, sweep.COLUMNS.index("diverged")] = 0.0
    table[:, sweep.COLUMNS.index("energy_j")] *= 5000.0  # labels like 102.5
    t = np.linspace(0.0, 60.0, 601)
    envelope = {"t": t, "pos_err": rng.lognormal(-2.0, 1.0, (32, 601))}
    figs = plotting.sweep_figures(table, sweep.COLUMNS, envelope)
    assert set(figs) == {"distributions", "envelope", "endurance"}
    for name, fig in figs.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        box = fig.bbox
        for ax in fig.axes:
            tight = ax.get_tightbbox(renderer)
            assert tight.x0 >= box.x0 - 1 and tight.x1 <= box.x1 + 1, (name, tight, box)
            assert tight.y0 >= box.y0 - 1 and tight.y1 <= box.y1 + 1, (name, tight, box)
        plt.close(fig)


def test_envelope_percentiles_are_nanpercentile_with_and_without_nan():
    """The envelope's bands: the fast path (no NaN) gives nanpercentile's numbers, and a
    diverged flight's NaN is still left out of its columns."""
    from quadjax.app import plotting

    e = np.random.default_rng(1).lognormal(-2.0, 1.0, (32, 601))
    q = [5, 25, 50, 75, 95]
    np.testing.assert_array_equal(plotting._percentiles(e, q), np.nanpercentile(e, q, axis=0))
    e[3, 100:] = np.nan
    got = plotting._percentiles(e, q)
    np.testing.assert_array_equal(got, np.nanpercentile(e, q, axis=0))
    np.testing.assert_array_equal(got[:, 200], np.percentile(np.delete(e[:, 200], 3), q))


def test_the_summary_statistics_are_numpys_over_the_healthy_finite_values():
    """statistics() over a strided view of a table (a sweep's metric columns, as run_sweep
    passes them) equals NumPy's mean / std / percentiles / max of each column's healthy,
    finite values computed from a contiguous copy, and the flags' counts over all flights;
    a column with no such value gives None."""
    from quadjax.analysis.statistics import statistics
    from quadjax.loop.metrics import NAMES, TABLE

    rng = np.random.default_rng(3)
    n = 1000
    table = rng.lognormal(size=(n, len(sweep.DRAW_COLUMNS) + len(NAMES)))
    metric = table[:, len(sweep.DRAW_COLUMNS) :]  # a strided view, not a copy
    col = {m: i for i, m in enumerate(NAMES)}
    flags = [m.name for m in TABLE if m.kind is bool]
    for name in flags:
        metric[:, col[name]] = rng.random(n) < 0.1
    some = [m.name for m in TABLE if m.kind is float]
    metric[::7, col[some[0]]] = np.nan  # non-finite values are left out
    metric[:, col[some[1]]] = np.inf  # no finite value at all
    s = statistics(metric, "afbc")
    copy = np.array(metric)
    ok = copy[:, col["diverged"]] < 0.5
    assert s["count"] == n and s["diverged"] == int((~ok).sum())
    for name in flags:
        assert s["metrics"][name]["count"] == int(copy[:, col[name]].sum())
    assert s["metrics"][some[1]] is None
    for name in some[:1] + some[2:]:
        v = copy[ok, col[name]]
        v = v[np.isfinite(v)]
        st = s["metrics"][name]
        assert st["mean"] == v.mean() and st["std"] == v.std() and st["max"] == v.max(), name
        assert [st["p5"], st["p50"], st["p95"]] == list(np.percentile(v, [5, 50, 95])), name
    # given as blocks of rows (a sweep's segment files, uneven), in passes that hold one
    # block: the same percentiles, maxima and counts exactly, the moments to rounding,
    # with negative values, signed zeros and ties among them
    metric[:, col[some[2]]] *= -1.0
    metric[: n // 2, col[some[3]]] = 0.0
    metric[n // 2 : n // 2 + 10, col[some[3]]] = -0.0
    metric[:, col[some[4]]] = np.round(metric[:, col[some[4]]], 1)
    held = statistics(metric, "afbc")
    edges = [0, 1, 300, 301, 777, n]
    blocks = [metric[a:b] for a, b in zip(edges[:-1], edges[1:], strict=True)]
    streamed = statistics(lambda: iter(blocks), "afbc")
    assert streamed["count"] == held["count"] and streamed["diverged"] == held["diverged"]
    for name, st in held["metrics"].items():
        if not isinstance(st, dict) or "mean" not in st:
            assert streamed["metrics"][name] == st, name
            continue
        for k, v in st.items():
            exact = k not in ("mean", "std")
            assert streamed["metrics"][name][k] == (v if exact else pytest.approx(v, rel=1e-12)), (
                name,
                k,
            )


def test_an_npz_written_a_block_of_rows_at_a_time_reads_back_whole(tmp_path):
    """files.write_npz_rows: np.load reads the rows of uneven blocks (one larger than a
    write) as the one array, with the arrays beside it; rows that do not fill the shape,
    or overflow it, are refused and leave no file."""
    from quadjax._base import files

    rng = np.random.default_rng(1)
    table = rng.standard_normal((files._ROWS_A_WRITE + 7, 5))
    cuts = [0, 3, 4, len(table)]
    blocks = (table[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True))
    files.write_npz_rows(
        tmp_path / "t.npz", "table", table.shape, blocks, names=np.asarray(list("abcde"))
    )
    with np.load(tmp_path / "t.npz") as z:
        np.testing.assert_array_equal(z["table"], table)
        assert list(z["names"]) == list("abcde")
    for rows in ([table[:3]], [table, table[:1]]):
        with pytest.raises(ValueError, match="rows"):
            files.write_npz_rows(tmp_path / "bad.npz", "table", table.shape, iter(rows))
        assert not list(tmp_path.glob("*bad.npz*"))
