"""Gain tuning: float64 gradient of the tuning loss, the loss falls, gains.json round-trips,
tuned gains are finite and positive, and no step recompiles."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import quadjax
from quadjax import io, tune
from quadjax.params import Saturation, as_arrays
from quadjax.sampling import sample_factors, trajectory_keys

from .conftest import jit_cache_size


def _problem(duration, batch, dtype):
    sc = quadjax.build(2, duration=duration)
    cfg = sc.config.replace(record_every=0, saturation=Saturation.SMOOTH)
    params = as_arrays(sc.params)
    gk, _ = trajectory_keys(11, np.arange(batch))
    fac = jnp.asarray(sample_factors(11, np.arange(batch), 0.4), dtype)
    lg = {n: jnp.log(getattr(params.gains, n)) for n in ("c1", "c2", "gamma")}

    def loss(lg):
        costs, _ = tune.flight_costs(
            lg, params, gk, fac, ref_fn=sc.ref_fn, config=cfg, weights=tune.LossWeights()
        )
        return jnp.mean(costs)

    return sc, loss, lg


def test_tuning_gradient_matches_central_differences_float64():
    with jax.enable_x64(True):
        _, loss, lg = _problem(0.3, 2, jnp.float64)
        loss = jax.jit(loss)
        g = jax.grad(loss)(lg)
        rng = np.random.default_rng(2)
        for _ in range(2):
            v = {k: jnp.asarray(rng.normal(size=6)) for k in lg}
            h = 1e-5
            plus = loss({k: lg[k] + h * v[k] for k in lg})
            minus = loss({k: lg[k] - h * v[k] for k in lg})
            fd = float(plus - minus) / (2 * h)
            ad = float(sum(jnp.vdot(g[k], v[k]) for k in lg))
            assert abs(ad - fd) <= 1e-5 * abs(fd) + 1e-10, (ad, fd)


@pytest.mark.slow  # the float64 gradient check and the end-to-end run cover this in CI
def test_loss_falls_on_a_small_problem():
    _, loss, lg = _problem(1.0, 4, jnp.float32)
    opt = optax.adam(0.05)
    state = opt.init(lg)
    step = jax.jit(
        lambda lg, s: (lambda l, g: (l, *opt.update(g, s, lg)))(*jax.value_and_grad(loss)(lg))
    )
    first = None
    for _ in range(8):
        l, updates, state = step(lg, state)
        lg = optax.apply_updates(lg, updates)
        first = float(l) if first is None else first
    assert float(loss(lg)) < 0.9 * first


def test_tune_end_to_end_small(tmp_path):
    sc = quadjax.build(2, duration=1.0)
    spec = tune.TuneSpec(steps=3, batch=2, val_every=2, val_count=4)
    res = tune.tune(sc, spec)
    for n in ("c1", "c2", "gamma"):
        v = np.asarray(getattr(res.gains, n))
        assert v.shape == (6,) and np.all(np.isfinite(v)) and np.all(v > 0)
    assert [r["step"] for r in res.history] == [0, 1, 2, 3]
    assert jit_cache_size(tune._train_step) == 1  # no recompilation across steps
    io.write_tune(tmp_path, res, spec, sc)
    back = quadjax.load_gains(tmp_path / "gains.json")
    for n in quadjax.params.GAIN_NAMES:
        np.testing.assert_array_equal(
            np.asarray(getattr(back, n)), np.asarray(getattr(res.gains, n))
        )
    written = json.loads((tmp_path / "gains.json").read_text())
    assert set(written) == {*quadjax.params.GAIN_NAMES, "provenance"}
    assert written["provenance"]["steps"] == 3 and written["provenance"]["method"] == "adam"
    header = (tmp_path / "history.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["step", "train_loss", "val_loss", "grad_norm"] and "c1_z" in header
    assert (tmp_path / "loss.png").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["observer_xy"] == "virtual" and summary["steps"] == 3


def test_per_flight_gradient_columns_are_each_flights_own():
    """The tuner's per-trajectory gradients: with the log-gains copied to every flight
    (6, B), column i of the gradient of sum_i J_i is flight i's gradient alone."""
    with jax.enable_x64(True):
        sc = quadjax.build(2, duration=0.2)
        cfg = sc.config.replace(record_every=0, saturation=Saturation.SMOOTH)
        params = as_arrays(sc.params)
        gk, _ = trajectory_keys(3, np.arange(3))
        fac = jnp.asarray(sample_factors(3, np.arange(3), 0.4), jnp.float64)
        lg = {"c1": jnp.log(params.gains.c1)}
        kw = {"ref_fn": sc.ref_fn, "config": cfg, "weights": tune.LossWeights()}

        def total(lg, k, f):
            return jnp.sum(tune.flight_costs(lg, params, k, f, **kw)[0])

        per_flight = {"c1": jnp.broadcast_to(lg["c1"][:, None], (6, 3))}
        cols = jax.grad(total)(per_flight, gk, fac)["c1"]
        for i in range(3):
            own = jax.grad(total)(lg, gk[i : i + 1], fac[i : i + 1])["c1"]
            np.testing.assert_allclose(cols[:, i], own, rtol=1e-9, atol=1e-14)


def test_gains_json_keeps_its_provenance_apart(tmp_path):
    """gains.json carries where it came from; --gains reads the arrays and ignores it."""
    from quadjax import io

    sc = quadjax.build(2, duration=0.2)
    res = tune.TuneResult(quadjax.Gains(c1=np.array([1.0, 1, 1, 2, 2, 2])), ("c1",),
                          [{"val_loss": 0.3}, {"val_loss": 0.2}], 1, 0.0, 0.0)  # fmt: skip
    spec = tune.TuneSpec(steps=1, batch=2, base_seed=5)
    io.save_gains(tmp_path / "g.json", res.gains, io.tune_provenance(res, spec, sc, "quadjax tune"))
    d = json.loads((tmp_path / "g.json").read_text())
    p = d["provenance"]
    assert p["method"] == "adam" and p["loss"] == "mean" and p["base_seed"] == 5
    assert p["validation_score_best"] == 0.2 and p["jax_version"] == jax.__version__
    assert p["command"] == "quadjax tune" and p["quadjax_version"]
    g = quadjax.load_gains(tmp_path / "g.json")
    np.testing.assert_array_equal(g.c1, [1.0, 1, 1, 2, 2, 2])
