"""What a failed command leaves (nothing: the folder as it was), what a refused input says
(the file and the field the user gave), and no non-finite number that goes unannounced.
docs/reliability.md lists each promise with its test."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import quadjax
from quadjax._base import files
from quadjax.analysis import design_point, statistics
from quadjax.app.cli import main
from quadjax.loop import metrics
from quadjax.models import battery_presets


def _tree(folder: Path):
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): None if p.is_dir() else p.read_bytes()
            for p in sorted(folder.rglob("*"))}  # fmt: skip


def _finished(folder: Path) -> dict:
    folder.mkdir(parents=True)
    (folder / files.MANIFEST).write_text('{"command": "sweep", "fields": {"a": 1}}\n')
    (folder / "summary.json").write_text('{"old": true}\n')
    (folder / "chunks").mkdir()
    (folder / "chunks" / "c0.npz").write_bytes(b"old chunk")
    return _tree(folder)


# -- RunFolder: the transaction ---------------------------------------------------------


@pytest.mark.parametrize("state", ["absent", "empty", "finished"])
def test_a_failing_run_leaves_the_folder_as_it_found_it(tmp_path, state):
    out = tmp_path / "parent" / "out"
    if state == "empty":
        out.mkdir(parents=True)
    before = _finished(out) if state == "finished" else _tree(out)
    around = sorted(p.name for p in tmp_path.iterdir())
    for exc in (ValueError("boom"), KeyboardInterrupt(), files.WriteError(28, "disk full")):
        with pytest.raises(type(exc)):
            with files.RunFolder(out, "unused", "sweep", {"a": 2}, force=True) as f:
                (f.path / "summary.json").write_text("new")
                (f.path / "metrics.csv").write_text("partial")
                raise exc
        assert _tree(out) == before, exc
        assert sorted(p.name for p in tmp_path.iterdir()) == around  # nothing beside it
        if state == "absent":
            assert not (tmp_path / "parent").exists()  # nor the folders made for it


def test_a_refusal_on_entry_leaves_the_folder_as_it_found_it(tmp_path):
    out = tmp_path / "out"
    before = _finished(out)
    with pytest.raises(quadjax.ValidationError, match="another spec"):
        with files.RunFolder(out, "unused", "sweep", {"a": 2}, force=False, resume=True):
            pass
    assert _tree(out) == before


def test_force_swaps_the_new_results_in_only_when_the_run_succeeds(tmp_path):
    out = tmp_path / "out"
    _finished(out)
    with files.RunFolder(out, "unused", "simulate", {"b": 1}, force=True) as f:
        assert f.path != out and f.staged  # written beside
        (f.path / "summary.json").write_text("new")
        assert json.loads((out / "summary.json").read_text()) == {"old": True}
        f.finish()
    assert sorted(_tree(out)) == [files.MANIFEST, "summary.json"]
    assert (out / "summary.json").read_text() == "new"
    assert json.loads((out / files.MANIFEST).read_text())["command"] == "simulate"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_interrupted_run_keeps_its_progress_and_nothing_else(tmp_path):
    """The one exception: progress under ``keep`` (a sweep's chunks), with the run.json
    that describes it, stays for --resume; the rest the run made is removed."""
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with files.RunFolder(out, "unused", "sweep", {"a": 1}, force=False,
                             keep=("chunks",)) as f:  # fmt: skip
            (out / "chunks").mkdir()
            (out / "chunks" / "c0.npz").write_bytes(b"chunk")
            (out / "metrics.csv").write_text("partial")
            raise KeyboardInterrupt
    assert f.kept
    assert sorted(_tree(out)) == ["chunks", "chunks/c0.npz", files.MANIFEST]


def test_a_second_writer_is_refused_and_the_lock_leaves_with_the_run(tmp_path):
    out = tmp_path / "out"
    with files.RunFolder(out, "unused", "sweep", {}, force=False) as f:
        with pytest.raises(quadjax.ValidationError, match="in use by another"):
            with files.RunFolder(out, "unused", "sweep", {}, force=False, resume=True):
                pass
        f.finish()
    assert sorted(_tree(out)) == [files.MANIFEST]  # no lock file left behind


# -- the command line -------------------------------------------------------------------


def _cli(args, cwd, limit_kib=None):
    cmd = [sys.executable, "-m", "quadjax", *args]
    if limit_kib is not None:
        cmd = ["bash", "-c", f'ulimit -f {limit_kib} && exec "$@"', "bash", *cmd]
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR" or
           limit_kib is None}  # fmt: skip
    env["XDG_CACHE_HOME"] = str(cwd / "cache")
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, timeout=600)
    return p.returncode, p.stdout, p.stderr


def test_a_refused_replay_leaves_the_folder_reusable(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "worst.npz").write_bytes(b"PK\x03\x04 cut short")
    (tmp_path / "worst.json").write_text("{}")
    (tmp_path / "metrics.csv").write_text("a,b\n")
    for replay, says in (("worst.npz", "worst case file worst.npz: cannot read, not a "
                          "complete npz"), ("metrics.csv", "expected a worst case's worst.npz")):  # fmt: skip
        rc, _, err = _cli(["simulate", "--replay", replay, "--out", "out"], tmp_path)
        assert rc == 2 and says in err and "Traceback" not in err, err
        assert err.startswith("quadjax simulate: error: --replay: "), err
        assert _tree(out) == {}
    rc, _, err = _cli(["simulate", "--duration", "0.2", "--out", "out"], tmp_path)
    assert rc == 0, err


def test_a_failed_forced_run_leaves_the_finished_folder_unchanged(tmp_path):
    """A full disk (RLIMIT_FSIZE) in a --force run into a finished folder: the folder keeps
    its results and its run.json, which still describes them."""
    out = tmp_path / "out"
    before = _finished(out)
    rc, _, err = _cli(["simulate", "--duration", "10", "--out", "out", "--force"], tmp_path,
                      limit_kib=64)  # fmt: skip
    assert rc == 1 and "File too large" in err, err
    assert _tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "cache") == ["out"]


def test_errors_in_a_worst_json_name_the_file_not_flags_never_given(tmp_path):
    sc = quadjax.build(2, duration=0.2)
    from quadjax.app import inputs

    settings = inputs.flight_settings(sc)
    settings["dt"] = -1.0
    settings["gains"]["c1"] = [1.0, 2.0]
    (tmp_path / "worst.json").write_text(json.dumps({"flight": settings, "margin": 1.0,
                                                      "margin_name": "max_tilt"}))  # fmt: skip
    np.savez(tmp_path / "worst.npz", factors=np.ones(4, np.float32))
    rc, _, err = _cli(["simulate", "--replay", "worst.npz"], tmp_path)
    assert rc == 2 and "worst case file worst.json: flight." in err, err
    assert "--dt" not in err and "--gains" not in err, err


def _battery(**change) -> dict:
    paper = battery_presets.PRESETS["paper"]
    d = {f: float(getattr(paper, f)) for f in battery_presets.DATASHEET_FIELDS}
    return {**d, **change}


@pytest.mark.parametrize(
    "name, content, says",
    [
        ("gains", {"c1": [1e300] * 6}, "c1 = "),  # inf after the cast to float32
        ("gains", {"gamma": [1e7] * 6}, "gamma = "),
        ("noise", {"x": 1e30}, "x = 1e+30"),
        ("noise", {"phi": 10.0}, "phi = 10"),
        ("battery", _battery(q=1e30), ".q = 1e+30"),
        ("battery", _battery(v_cutoff=5.0), ".v_cutoff = 5"),  # above full: v_cutoff, not v_exp
    ],
)
def test_absurd_values_in_input_files_are_refused_naming_file_and_field(
    tmp_path, capsys, name, content, says
):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(content))
    flag = {"gains": "--gains", "noise": "--sensor-noise", "battery": "--battery"}[name]
    rc = main(["simulate", flag, str(path), "--duration", "0.2", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "out").exists()
    assert says in err and str(path) in err and len(err.strip().splitlines()) == 1, err


# -- numbers ----------------------------------------------------------------------------


def test_json_refuses_a_non_finite_number_before_writing(tmp_path):
    path = tmp_path / "s.json"
    with pytest.raises(files.NonFiniteError, match=r"a\.b\[1\] is inf"):
        files.write_json(path, {"a": {"b": [1.0, float("inf")]}})
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_a_diverged_flights_errors_are_nan_never_zero():
    """A flight frozen before it flew a step has accumulated no error: the tables say NaN
    (JSON: null beside diverged true), not 0 m."""
    zeros = {n: np.zeros(2) for n in metrics.NAMES}
    m = metrics.Metrics(**{**zeros, "diverged": np.array([True, False])})
    shown = metrics.as_reported(m)
    for n in metrics.ERRORS:
        assert np.isnan(getattr(shown, n)[0]) and getattr(shown, n)[1] == 0.0
    one = metrics.Metrics(
        **{n: v[0] for n, v in zeros.items()},
    )._replace(diverged=True)
    row = statistics.to_python(one, "afbc")
    assert row["diverged"] is True and all(row[n] is None for n in metrics.ERRORS)
    assert "rms_x" in metrics.ERRORS and "max_pos_err" in metrics.ERRORS


def test_importance_sampling_of_one_flight_has_a_point_and_no_interval():
    r = design_point.is_estimate([True], [np.log(1e-3)])
    assert r["p"] == pytest.approx(1e-3) and r["ci_low"] is None and r["ci_high"] is None
    json.dumps(r, allow_nan=False)


# -- the API validates like the CLI -----------------------------------------------------


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: quadjax.explore(7), "scenario"),
        (lambda: quadjax.explore(1, controller="nope"), "controller"),
        (lambda: quadjax.explore(1, duration=float("nan")), "duration"),
        (lambda: quadjax.animate(3, "a.gif"), "flight"),
        (lambda: quadjax.plot_sweep({"not": "a sweep"}), "result"),
    ],
)
def test_the_api_raises_validation_errors_naming_the_field(call, field):
    with pytest.raises(quadjax.ValidationError) as e:
        call()
    assert e.value.field == field


def test_load_sweep_refuses_a_folder_that_lost_rows(tmp_path):
    out = tmp_path / "sweep"
    assert main(["sweep", "--scenario", "1", "--seeds", "4", "--duration", "0.2", "--out",
                 str(out)]) == 0  # fmt: skip
    assert quadjax.load_sweep(out).table.shape[0] == 4
    lines = (out / "metrics.csv").read_text().splitlines()
    (out / "metrics.csv").write_text("\n".join(lines[:1]) + "\n")  # the header alone
    with pytest.raises(quadjax.ValidationError, match="metrics.csv holds 0 rows"):
        quadjax.load_sweep(out)
    (out / "metrics.csv").unlink()
    (out / "table.npz").unlink()
    with pytest.raises(quadjax.ValidationError, match="not a sweep's output"):
        quadjax.load_sweep(out)


def test_the_smallest_valid_settings_are_accepted():
    """Bounds that relate counts never refuse a default the user did not set: one IS
    flight keeps FORM's default starts (its search is counted on top of the flights)."""
    from quadjax.analysis import falsification, reliability

    assert reliability.FailureSpec(flights=1, method="is").form_starts == 8
    assert falsification.WorstCaseSpec(budget=48, starts=16).steps == 1
    assert quadjax.TuneSpec(steps=1, batch=1).val_every == 5


def test_a_gradient_flight_has_a_bounded_length():
    sc = quadjax.build(2, duration=3601.0, record_every=0)
    from quadjax.analysis import elasticities, falsification

    for call in (lambda: quadjax.tune(sc, quadjax.TuneSpec(steps=1, batch=1)),
                 lambda: falsification.search(sc, falsification.WorstCaseSpec()),
                 lambda: elasticities.sensitivity(sc)):  # fmt: skip
        with pytest.raises(quadjax.ValidationError, match="at most 3600 s") as e:
            call()
        assert e.value.field == "duration"


def test_force_into_the_current_folder_swaps_it_too(tmp_path, monkeypatch):
    """``--out .`` (a path with no name of its own) is written beside and swapped in."""
    out = tmp_path / "here"
    _finished(out)
    monkeypatch.chdir(out)
    with files.RunFolder(".", "unused", "simulate", {}, force=True) as f:
        (f.path / "summary.json").write_text("new")
        f.finish()
    assert (out / "summary.json").read_text() == "new" and not (out / "chunks").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here"]


def test_a_folder_that_cannot_be_locked_is_a_clean_error(tmp_path):
    out = tmp_path / "out"
    (out / files.LOCK).mkdir(parents=True)  # the lock's name taken by a folder
    before = _tree(out)
    with pytest.raises(quadjax.ValidationError, match="cannot write in it") as e:
        with files.RunFolder(out, "unused", "simulate", {}, force=False):
            pass
    assert e.value.field == "out" and _tree(out) == before
