"""Faults survived: damaged and foreign chunk files and checkpoints, resumes of another spec,
ranges that depend on the machine, kill -9 at several moments, a disk that fills up, two
writers on one folder, and keys as JAX users write them. docs/reliability.md lists each
with its outcome."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import quadjax
from quadjax._base import files
from quadjax.analysis import tuning as tune
from quadjax.app.cli import main

# 4 chunks of 128 flights of 4 s: long enough (about a second each on 2 cores) that a kill
# lands between chunks, short enough for the default suite
SWEEP = ["sweep", "--scenario", "1", "--seeds", "512", "--inertia-spread", "0.4",
         "--duration", "4", "--chunk", "128", "--save-every", "128", "--envelope", "0"]  # fmt: skip
TUNE = ["tune", "--scenario", "2", "--steps", "4", "--batch", "4", "--duration", "0.5",
        "--val-every", "2", "--val-count", "4", "--val-duration", "0.5"]  # fmt: skip


def _start(args, out, file_limit_kib=None, **kw):
    cmd = [sys.executable, "-m", "quadjax", *args, "--out", str(out)]
    if file_limit_kib is not None:  # RLIMIT_FSIZE, set by the shell (no fork hook in a JAX process)
        cmd = ["bash", "-c", f'ulimit -f {file_limit_kib} && exec "$@"', "bash", *cmd]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _cli(args, out, **kw):
    p = _start(args, out, **kw)
    stdout, stderr = p.communicate(timeout=600)
    return p.returncode, stdout, stderr


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    """An uninterrupted sweep of :data:`SWEEP`: (folder, its metrics.csv text)."""
    out = tmp_path_factory.mktemp("faults") / "full"
    rc, _, err = _cli(SWEEP, out)
    assert rc == 0, err
    assert len(list((out / "chunks").glob("*.npz"))) == 4
    # too small a sweep to repay compiling its loop whole (cli.WHOLE_LOOPS_MIN_FLIGHT_STEPS)
    assert not json.loads((out / "summary.json").read_text())["performance"]["whole_loops"]
    return out, (out / "metrics.csv").read_text()


def _copy(src: Path, dst: Path):
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.is_file() and p.name != files.LOCK:
            (dst / p.name).write_bytes(p.read_bytes())
    (dst / "chunks").mkdir()
    for p in (src / "chunks").iterdir():
        (dst / "chunks" / p.name).write_bytes(p.read_bytes())


def _chunks(folder):
    return sorted((Path(folder) / "chunks").glob("*.npz"))


# -- chunk files that verify themselves ------------------------------------------------


def test_checked_npz_detects_truncation_corruption_and_another_owner(tmp_path):
    p = tmp_path / "a.npz"
    table = np.arange(12.0).reshape(3, 4)
    files.write_checked_npz(p, "spec-a", table=table)
    np.testing.assert_array_equal(files.read_checked_npz(p, "spec-a")["table"], table)
    with pytest.raises(files.DamagedFile, match="another spec"):
        files.read_checked_npz(p, "spec-b")
    data = p.read_bytes()
    for bad in (data[: len(data) // 2], b"", b"not a zip file at all"):
        p.write_bytes(bad)
        with pytest.raises(files.DamagedFile, match="unreadable"):
            files.read_checked_npz(p, "spec-a")
    # a valid npz whose arrays changed after its checksum was taken
    files.write_checked_npz(p, "spec-a", table=table)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["table"] = arrays["table"] + 1
    np.savez(p, **arrays)
    with pytest.raises(files.DamagedFile, match="checksum"):
        files.read_checked_npz(p, "spec-a")
    # a plain npz (no owner, no checksum)
    np.savez(p, table=table)
    with pytest.raises(files.DamagedFile, match="no owner"):
        files.read_checked_npz(p, "spec-a")
    aside = files.set_aside(p)
    assert aside.name == "a.npz.damaged" and not p.exists()
    p.write_bytes(b"x")
    assert files.set_aside(p).name == "a.npz.damaged-2"


@pytest.mark.xdist_group("finished_sweep")  # one worker builds the fixture
def test_damaged_and_foreign_chunks_are_set_aside_and_recomputed(finished_sweep, tmp_path):
    src, csv = finished_sweep
    out = tmp_path / "sw"
    _copy(src, out)
    chunks = _chunks(out)
    data = chunks[1].read_bytes()
    chunks[1].write_bytes(data[: len(data) // 3])  # truncated
    # a well-formed chunk of another spec under this spec's name
    files.write_checked_npz(chunks[2], "0123456789abcdef", table=np.zeros((128, 30)))
    (out / "metrics.csv").unlink()
    rc, _, err = _cli([*SWEEP, "--resume"], out)
    assert rc == 0, err
    assert "Traceback" not in err
    assert f"{chunks[1]} is damaged (unreadable" in err
    assert f"{chunks[2]} is damaged (belongs to another spec" in err
    assert (out / "metrics.csv").read_text() == csv
    assert (out / "chunks" / (chunks[1].name + ".damaged")).exists()  # set aside, not deleted
    assert (out / "chunks" / (chunks[2].name + ".damaged")).exists()


# -- a folder belongs to one spec ------------------------------------------------------


@pytest.mark.xdist_group("finished_sweep")  # one worker builds the fixture
def test_resume_of_another_spec_is_refused_and_nothing_changes(finished_sweep, tmp_path, capsys):
    src, csv = finished_sweep
    out = tmp_path / "sw"
    _copy(src, out)
    results = lambda: {  # noqa: E731
        p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != files.LOCK
    }
    before = results()
    args = [a if a != "0.4" else "0.2" for a in SWEEP]
    assert main([*args, "--resume", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "inertia_spread: 0.4 there, 0.2 now" in err, err
    assert results() == before
    with pytest.raises(SystemExit, match="2"):  # simulate has no --resume
        main(["simulate", "--duration", "0.1", "--resume", "--out", str(out)])
    capsys.readouterr()
    # another command's folder
    files.write_json(out / files.MANIFEST, {"command": "tune", "fields": {}})
    assert main([*SWEEP, "--resume", "--out", str(out)]) == 2
    assert "quadjax tune" in capsys.readouterr().err
    # results with no run.json
    (out / files.MANIFEST).unlink()
    assert main([*SWEEP, "--resume", "--out", str(out)]) == 2
    assert "no run.json" in capsys.readouterr().err
    assert (out / "metrics.csv").read_text() == csv


def test_claim_folder_names_every_differing_field(tmp_path):
    files.claim_folder(tmp_path, "sweep", {"a": 1, "b": {"c": [1, 2]}}, resume=False,
                       force=False)  # fmt: skip
    files.claim_folder(tmp_path, "sweep", {"a": 1, "b": {"c": (1, 2)}}, resume=True, force=False)
    with pytest.raises(quadjax.ValidationError, match=r"b\.c: \[1, 2\] there, \[1, 3\] now"):
        files.claim_folder(tmp_path, "sweep", {"a": 1, "b": {"c": [1, 3]}}, resume=True,
                           force=False)  # fmt: skip
    with pytest.raises(quadjax.ValidationError, match="d: None there, 4 now"):
        files.claim_folder(tmp_path, "sweep", {"a": 1, "b": {"c": [1, 2]}, "d": 4}, resume=True,
                           force=False)  # fmt: skip
    files.claim_folder(tmp_path, "sweep", {"a": 2}, resume=True, force=True)
    assert json.loads((tmp_path / files.MANIFEST).read_text())["fields"] == {"a": 2}


# -- ranges that depend on the machine -------------------------------------------------


def test_processes_above_the_core_count_are_refused_in_one_line(tmp_path, capsys):
    cores = len(os.sched_getaffinity(0))
    assert main(["sweep", "--processes", str(cores + 1), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"has {cores} CPU core" in err and str(cores + 1) in err
    assert f"[1, {cores}]" in err
    assert not (tmp_path / "o").exists()  # refused before anything was prepared


def test_a_chunk_larger_than_memory_is_refused(capsys):
    assert main(["sweep", "--chunk", str(10**12), "--seeds", "8", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "--chunk" in err and "GiB free" in err and "Traceback" not in err


# -- crashes ---------------------------------------------------------------------------


def _wait_for(cond, proc, limit=300):
    t0 = time.time()
    while not cond():
        assert proc.poll() is None, proc.communicate()[1]
        assert time.time() - t0 < limit
        time.sleep(0.02)


@pytest.mark.slow  # subprocesses; test_sweep's resume test is the default check
def test_kill_9_at_several_moments_then_resume_gives_the_uninterrupted_sweep(
    finished_sweep, tmp_path, capsys
):
    """Killed while compiling, then after one and after three finished chunks (each plus a
    random delay, so the kill lands anywhere in a chunk or its write), resumed each time."""
    _, csv = finished_sweep
    out, rng = tmp_path / "sw", random.Random(0)
    moments = [0, 1, 3]  # finished chunks to wait for before the kill
    for i, n in enumerate(moments):
        p = _start([*SWEEP, *(["--resume"] if i else [])], out)
        _wait_for(lambda: (out / files.MANIFEST).exists() and len(_chunks(out)) >= n, p)
        if i == 1:  # a second writer while the first holds the folder: refused at once
            assert main([*SWEEP, "--resume", "--out", str(out)]) == 2
            assert "in use by another quadjax command" in capsys.readouterr().err
        time.sleep(rng.uniform(0, 0.8))
        p.send_signal(signal.SIGKILL)
        p.wait()
        assert not (out / "metrics.csv").exists()
    rc, _, err = _cli([*SWEEP, "--resume"], out)
    assert rc == 0, err
    assert "damaged" not in err  # every chunk a kill left behind was whole
    assert (out / "metrics.csv").read_text() == csv
    assert not list(out.rglob(".*.tmp"))  # a killed write's temporary is cleared on resume


@pytest.mark.slow  # a subprocess tune killed and resumed; test_tune's in-process interrupt is the default check
def test_kill_9_of_a_tuning_run_then_resume_gives_the_uninterrupted_gains(tmp_path):
    """Killed before its first step (compiling or validating the starting gains), then
    after its second step plus a random delay; resumed each time."""
    whole = tmp_path / "whole"
    rc, _, err = _cli(TUNE, whole)
    assert rc == 0, err
    out = tmp_path / "part"
    ck = out / tune.CHECKPOINT
    rng = random.Random(0)

    def done_steps():  # the checkpoint is replaced atomically: always whole
        if not ck.exists():
            return 0
        with np.load(ck) as z:
            return json.loads(str(z["meta"]))["step"]

    p = _start(TUNE, out)
    _wait_for(lambda: (out / files.MANIFEST).exists(), p)
    time.sleep(rng.uniform(0, 1.0))
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert done_steps() == 0
    p = _start([*TUNE, "--resume"], out)  # no checkpoint yet: starts over
    _wait_for(lambda: done_steps() >= 2, p)
    time.sleep(rng.uniform(0, 0.3))
    p.send_signal(signal.SIGKILL)
    p.wait()
    rc, _, err = _cli([*TUNE, "--resume"], out)
    assert rc == 0, err
    a = json.loads((whole / "gains.json").read_text())
    b = json.loads((out / "gains.json").read_text())
    assert {k: v for k, v in a.items() if k != "provenance"} == {
        k: v for k, v in b.items() if k != "provenance"
    }
    assert a["provenance"]["best_step"] == b["provenance"]["best_step"]
    assert not list(out.rglob(".*.tmp"))


def test_a_damaged_tuning_checkpoint_is_a_clean_error(tmp_path, capsys):
    out = tmp_path / "t"
    out.mkdir()
    files.claim_folder(out, "tune", {}, resume=False, force=False)
    (out / tune.CHECKPOINT).write_bytes(b"PK\x03\x04 truncated")
    assert main([*TUNE, "--resume", "--force", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "is damaged" in err and "without --resume" in err, err
    assert str(out / tune.CHECKPOINT) in err


def test_a_full_disk_fails_in_one_line_and_leaves_no_partial_file(tmp_path):
    """RLIMIT_FSIZE (``ulimit -f``): any write past 64 KiB fails with EFBIG, as on a full
    disk. The first large file is not written, the command stops there in one line naming
    it, and the folder it made is gone: a failed command leaves --out as it found it."""
    out = tmp_path / "o"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")  # the CLI's own cache fails to write too
    env.pop("QUADJAX_CACHE", None)
    rc, _, err = _cli(["simulate", "--scenario", "1", "--duration", "10"], out,
                      file_limit_kib=64, env=env)  # fmt: skip
    assert rc == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot write" in lines[0] and "File too large" in lines[0], err
    failed = Path(lines[0].split("cannot write ")[1].split(" (")[0])
    assert failed.parent == out and not failed.exists()
    assert not out.exists()  # nor run.json, the lock or the files that fitted


# -- keys ------------------------------------------------------------------------------


def test_raw_and_typed_keys_give_the_same_numbers():
    raw, typed = jax.random.PRNGKey(123), jax.random.key(123)
    np.testing.assert_array_equal(
        quadjax.dryden_gust(raw, 200, 1e-3), quadjax.dryden_gust(typed, 200, 1e-3)
    )
    sc = quadjax.build(2, duration=0.2, record_every=0)
    params = quadjax.params.as_arrays(sc.params)
    batch_raw = jax.vmap(jax.random.PRNGKey)(np.arange(3))  # (3, 2) uint32
    batch_typed = jax.vmap(jax.random.key)(np.arange(3))
    _, _, m_raw = quadjax.rollout_jit(params, batch_raw, sc.ref_fn, sc.config)
    _, _, m_typed = quadjax.rollout_jit(params, batch_typed, sc.ref_fn, sc.config)
    for a, b in zip(m_raw, m_typed, strict=True):
        np.testing.assert_array_equal(a, b)
    for bad in (0, np.zeros(3, np.uint32), np.zeros(2, np.float32)):
        with pytest.raises(quadjax.ValidationError, match="jax.random.PRNGKey"):
            quadjax.dryden_gust(bad, 10, 1e-3)


def test_compare_without_an_envelope_writes_its_table(tmp_path):
    from quadjax.analysis import comparison
    from quadjax.app import reports

    r = comparison.compare(["afbc"], count=8, duration=0.5, envelope=0, scenario3_duration=0.5)
    assert r.envelopes == {} and len(r.rows) == 2 and r.to_pandas().shape[0] == 2
    reports.write_compare(tmp_path, r)
    assert (tmp_path / "compare.csv").read_text().count("\n") == 3
    assert (tmp_path / "errors.png").exists() and not (tmp_path / "envelope.png").exists()
