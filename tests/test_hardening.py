"""Bad input, gains files, float32 vs float64, property-based checks, interrupted sweeps."""

import math
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import quadjax
from quadjax._base.validation import ValidationError
from quadjax.app import inputs
from quadjax.loop.checks import gains_from_mapping
from quadjax.models import plant
from tests.helpers import run_cli


def _cli(*args):
    return run_cli(*args)


@pytest.mark.parametrize(
    "content,key",
    [
        ('{"c1": [1, 2, 3]}', "c1"),
        ('{"c9": [1, 1, 1, 1, 1, 1]}', "c9"),
        ('{"c2": [1, 1, NaN, 1, 1, 1]}', "c2"),
        ('{"gamma": [1, 1, 1, 1, 1, Infinity]}', "gamma"),
        ('{"k1": [1, 1, 1, 1, 1, -1]}', "k1"),
        ('{"c1": "fast"}', "c1"),
        ("c1 = 3\n", "JSON"),
        ("[1, 2]", "object"),
    ],
)
def test_bad_gains_files_name_the_key(tmp_path, content, key):
    f = tmp_path / "g.json"
    f.write_text(content)
    with pytest.raises(ValidationError, match=key):
        inputs.load_gains(f)
    r = _cli(
        "simulate",
        "--scenario",
        "1",
        "--duration",
        "0.1",
        "--gains",
        str(f),
        "--out",
        str(tmp_path / "o"),
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and key in r.stderr
    assert not (tmp_path / "o" / "trajectory.npz").exists()


@pytest.mark.parametrize(
    "args,field",
    [
        (["sweep", "--scenario", "1", "--seeds", "0", "--inertia-spread", "0.4"], "seeds"),
        (["sweep", "--scenario", "1", "--seeds", "4", "--inertia-spread", "1.0"], "inertia-spread"),
        (["sweep", "--scenario", "4", "--seeds", "4", "--inertia-spread", "0.1"], "scenario"),
        (
            ["sweep", "--scenario", "1", "--seeds", "4", "--inertia-spread", "0.1", "--chunk", "0"],
            "chunk",
        ),
        (["tune", "--scenario", "2", "--steps", "0", "--batch", "2"], "steps"),
        (["tune", "--scenario", "2", "--steps", "2", "--batch", "2", "--lr", "nan"], "lr"),
        (["tune", "--scenario", "2", "--steps", "2", "--batch", "2", "--tune", "c1,zeta"], "tune"),
        (["simulate", "--scenario", "1", "--dt", "nan"], "dt"),
        (["simulate", "--scenario", "1", "--duration", "-5"], "duration"),
        (["simulate", "--scenario", "x"], "scenario"),
    ],
)
def test_cli_rejects_bad_values_without_traceback(tmp_path, args, field):
    r = _cli(*args, "--out", str(tmp_path / "o"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and field in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@settings(max_examples=40, deadline=None)
@given(
    dt=st.floats(allow_nan=True, allow_infinity=True),
    duration=st.floats(allow_nan=True, allow_infinity=True),
)
def test_build_accepts_exactly_the_documented_ranges(dt, duration):
    ok = (
        math.isfinite(dt)
        and 1e-6 <= dt <= 0.02
        and math.isfinite(duration)
        and dt <= duration <= 1e6
    )
    try:
        quadjax.build(1, dt=dt, duration=duration)
        accepted = True
    except ValidationError as e:
        accepted = False
        assert ("dt" in str(e)) or ("duration" in str(e))
    assert accepted == ok


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=6, max_size=6),
    st.sampled_from(quadjax.params.GAIN_NAMES),
)
def test_gain_validation_matches_sign_rules(values, name):
    strict = name in ("c1", "c2", "iota", "k1", "k2")
    arr = np.asarray(values)
    ok = bool(np.all(arr > 0)) if strict else bool(np.all(arr >= 0))
    try:
        gains_from_mapping({name: values}, quadjax.get_controller("afbc"))
        assert ok
    except ValidationError as e:
        assert not ok and name in str(e)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 8, allow_nan=False), min_size=4, max_size=4))
def test_mixing_round_trip_property(forces):
    f = jnp.asarray(forces, jnp.float32)
    u = plant.mixing(f)
    np.testing.assert_allclose(plant.inverse_mixing(u), f, atol=1e-5)
    assert float(u[3]) == pytest.approx(sum(forces), rel=1e-5, abs=1e-5)
    # saturation is a no-op inside the box
    np.testing.assert_allclose(plant.saturate(f, 8.0), f, atol=1e-30)  # XLA flushes denormals


def test_float64_agrees_with_float32():
    """Stated tolerance: over scenario 1 (20 s), positions within 2 mm and metrics within 1 %."""
    with jax.enable_x64(False):  # also under JAX_ENABLE_X64=1 (CI's float64 pass)
        f32 = quadjax.simulate(1, duration=20.0)
    with jax.enable_x64(True):
        f64 = quadjax.simulate(1, duration=20.0)
    assert f64.samples.pos.dtype == np.float64 and f32.samples.pos.dtype == np.float32
    assert np.abs(f64.samples.pos - f32.samples.pos).max() < 2e-3
    np.testing.assert_allclose(f64.metrics.energy_j, f32.metrics.energy_j, rtol=1e-3)
    np.testing.assert_allclose(
        f64.metrics.max_abs_err[:3], f32.metrics.max_abs_err[:3], rtol=0.01, atol=2e-4
    )


@pytest.mark.slow  # a subprocess sweep interrupted; test_sweep's resume test is the default check
@pytest.mark.optimized  # exact bits across one device (in-process) and two (the subprocess)
def test_sigint_then_resume_gives_the_uninterrupted_metrics(tmp_path):
    # chunks long enough (128 flights of 4 s, a second or so each) that the signal lands
    # mid-sweep; a CPU chunk is at least 64 flights per device (quadjax.analysis.sweep.LANES)
    args = ["sweep", "--scenario", "1", "--seeds", "384", "--inertia-spread", "0.4",
            "--duration", "4", "--chunk", "128", "--save-every", "128", "--envelope", "0"]  # fmt: skip
    full = tmp_path / "full"
    assert _cli(*args, "--out", str(full)).returncode == 0
    n_chunks = len(list((full / "chunks").glob("*.npz")))
    assert n_chunks >= 2
    part = tmp_path / "part"
    proc = subprocess.Popen([sys.executable, "-m", "quadjax", *args, "--out", str(part)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    t0 = time.time()
    while not list((part / "chunks").glob("*.npz")) if (part / "chunks").exists() else True:
        assert time.time() - t0 < 300 and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    assert not (part / "metrics.csv").exists()
    done = len(list((part / "chunks").glob("*.npz")))
    assert 1 <= done < n_chunks
    r = _cli(*args, "--out", str(part), "--resume")
    assert r.returncode == 0, r.stderr
    assert (part / "metrics.csv").read_text() == (full / "metrics.csv").read_text()


def test_default_gains_and_initial_conditions_cannot_be_written_in_place():
    g = quadjax.Gains()
    with pytest.raises(ValueError):
        g.c1[4] = 8.0
    with pytest.raises(ValueError):
        c1 = g.c1
        c1 *= 2
    ic = quadjax.params.InitialConditions()
    with pytest.raises(ValueError):
        ic.x1hat[3] = 0.0
    np.testing.assert_array_equal(quadjax.Gains().c1, [0.3, 0.4, 1.0, 3.0, 5.0, 3.0])
    np.testing.assert_array_equal(quadjax.params.InitialConditions().x1hat, [0, 0, 0.179, 2, 0, 0])
