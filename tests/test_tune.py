"""Gain tuning: float64 gradient of the tuning loss, the loss falls, gains.json round-trips,
tuned gains are finite and positive, and no step recompiles."""

import json
import os
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import quadjax
from quadjax._base import compiling
from quadjax._base.compiling import jit
from quadjax.analysis import sampling
from quadjax.analysis import tuning as tune
from quadjax.analysis.sampling import sample_factors, trajectory_keys
from quadjax.app import inputs, reports
from quadjax.loop import disturbance
from quadjax.params import Saturation, as_arrays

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
        g, loss = jit(jax.grad(loss))(lg), jit(loss)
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
    step = jit(
        lambda lg, s: (lambda l, g: (l, *opt.update(g, s, lg)))(*jax.value_and_grad(loss)(lg))
    )
    first = None
    for _ in range(8):
        l, updates, state = step(lg, state)
        lg = optax.apply_updates(lg, updates)
        first = float(l) if first is None else first
    assert float(loss(lg)) < 0.9 * first


def test_tune_end_to_end_small_lowers_the_validation_loss(tmp_path):
    sc = quadjax.build(2, duration=1.0)
    spec = tune.TuneSpec(steps=4, batch=4, val_every=2, val_count=8, val_duration=1.0)
    compiled = jit_cache_size(tune.methods._adam_step_quick)
    res = quadjax.tune(sc, spec)
    start, best = res.history[0]["val_loss"], min(v for v in res.val_loss if np.isfinite(v))
    assert res.best_step > 0 and best < 0.97 * start  # adam's steps beat the paper's gains
    assert res.best_score == res.history[res.best_step]["val_loss"]  # the returned point's
    assert res.flights == 4 * 4 and res.to_pandas().shape[0] == 5
    for n in ("c1", "c2", "gamma"):
        v = np.asarray(getattr(res.gains, n))
        assert v.shape == (6,) and np.all(np.isfinite(v)) and np.all(v > 0)
    assert [r["step"] for r in res.history] == [0, 1, 2, 3, 4]
    assert jit_cache_size(tune.methods._adam_step_quick) <= compiled + 1  # one compile for 4 steps
    reports.write_tune(tmp_path, res, spec, sc)
    back = quadjax.load_gains(tmp_path / "gains.json")
    for n in quadjax.params.GAIN_NAMES:
        np.testing.assert_array_equal(
            np.asarray(getattr(back, n)), np.asarray(getattr(res.gains, n))
        )
    written = json.loads((tmp_path / "gains.json").read_text())
    assert set(written) == {*quadjax.params.GAIN_NAMES, "provenance"}
    assert written["provenance"]["steps"] == 4 and written["provenance"]["method"] == "adam"
    header = (tmp_path / "history.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["step", "train_loss", "val_loss", "grad_norm"] and "c1_z" in header
    assert (tmp_path / "loss.png").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["observer_xy"] == "virtual" and summary["steps"] == 4
    assert res.quick_compile and summary["quick_compile"]  # a short run (test_a_short_run_...)


@pytest.mark.slow  # two float64 gradient compiles; the float64 central-difference test is the default check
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
    from quadjax.app import reports

    sc = quadjax.build(2, duration=0.2)
    res = tune.TuneResult(quadjax.Gains(c1=np.array([1.0, 1, 1, 2, 2, 2])), ("c1",),
                          [{"val_loss": 0.3}, {"val_loss": 0.2}], 1, 0.0, 0.0,
                          best_score=0.2)  # fmt: skip
    spec = tune.TuneSpec(steps=1, batch=2, base_seed=5)
    inputs.save_gains(
        tmp_path / "g.json", res.gains, reports.tune_provenance(res, spec, sc, "quadjax tune")
    )
    d = json.loads((tmp_path / "g.json").read_text())
    p = d["provenance"]
    assert p["method"] == "adam" and p["loss"] == "mean" and p["base_seed"] == 5
    assert p["validation_score_best"] == 0.2 and p["jax_version"] == jax.__version__
    assert p["command"] == "quadjax tune" and p["quadjax_version"]
    g = quadjax.load_gains(tmp_path / "g.json")
    np.testing.assert_array_equal(g.c1, [1.0, 1, 1, 2, 2, 2])


def test_order_ratios_are_the_pole_rates_of_observer_and_loop():
    """The paper's x channel: observer s^2 + 8 s + 16 (double pole at 4 rad/s), loop
    s^2 + 15 s + 51 (poles 5.21 and 9.79 rad/s); psi: observer s^2 + 5 s + 10 (complex, rate
    2.5), loop s^2 + 3 s + 3 (complex, rate 1.5)."""
    with jax.enable_x64(True):
        r = np.asarray(tune.order_ratios(as_arrays(quadjax.Gains())))
        loop_x = min(abs(np.roots([1, 15, 51])))
        assert r[4] == pytest.approx(4.0 / loop_x, rel=1e-12)
        assert r[2] == pytest.approx(2.5 / 1.5, rel=1e-12)
        g = as_arrays(quadjax.Gains())
        bound = jnp.minimum(1.0, tune.order_ratios(g))
        assert float(tune.order_penalty(g, bound)) == 0.0  # the start is feasible
        fast = g._replace(c1=g.c1.at[3].set(12.0))  # z loop at ~12 rad/s, observer at 4
        expect = tune.ORDER_WEIGHT * (1.0 - float(tune.order_ratios(fast)[3])) ** 2
        assert float(tune.order_penalty(fast, bound)) == pytest.approx(expect, rel=1e-12)
        grad = jax.grad(lambda k1: tune.order_penalty(fast._replace(k1=k1), bound))(g.k1)
        assert np.all(np.isfinite(grad)) and grad[3] < 0  # a faster observer lowers it
    # the host's gains (NumPy, as a run checks them between steps) give the same ratios
    # without JAX: NumPy arrays out, equal to the traced path's float64
    host = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), quadjax.Gains())
    r_host = tune.order_ratios(host)
    assert type(r_host) is np.ndarray and np.allclose(r_host, r, rtol=1e-12, atol=0)
    assert type(tune.ordering.order_bound(host)) is np.ndarray
    assert tune.ordering.order_ok(host, tune.ordering.order_bound(host))
    assert not tune.ordering.order_ok(host._replace(c1=host.c1 * 0 + 12.0), np.ones(6))


def _interrupt_at(step):
    def hook(s):
        if s == step:
            raise KeyboardInterrupt

    return hook


@pytest.mark.parametrize(  # adversarial resumes adam's state and more; plain adam with -m slow
    "method", [pytest.param("adam", marks=pytest.mark.slow), "random", "cmaes", "adversarial"]
)
def test_resume_after_an_interrupt_gives_the_uninterrupted_result(method, tmp_path):
    if method == "cmaes":
        pytest.importorskip("evosax")
    sc = quadjax.build(2, duration=0.5)
    adv = {"adversary": tune.Adversary(count=1, steps=1)} if method == "adversarial" else {}
    method = "adam" if adv else method
    spec = tune.TuneSpec(
        steps=4, batch=4, val_every=2, val_count=4, method=method, val_duration=0.5, **adv
    )
    whole = tune.tune(sc, spec)
    traced = jit_cache_size(tune.methods._adam_step_quick)
    ck = tmp_path / tune.CHECKPOINT
    with pytest.raises(KeyboardInterrupt):
        tune.tune(sc, spec, checkpoint=ck, on_step=_interrupt_at(2))
    resumed = tune.tune(sc, spec, checkpoint=ck, resume=True)
    # the later runs reuse the first one's traced step (one optax chain per learning rate)
    assert jit_cache_size(tune.methods._adam_step_quick) == traced
    for n in quadjax.params.GAIN_NAMES:
        np.testing.assert_array_equal(getattr(resumed.gains, n), getattr(whole.gains, n))
    assert resumed.best_step == whole.best_step
    drop = ("step_s", "wall_s")
    strip = lambda h: [{k: v for k, v in r.items() if k not in drop} for r in h]  # noqa: E731
    assert strip(resumed.history) == strip(whole.history)
    per_step = 4 + (2 if adv else 0)  # and the hardened flight and its ascent
    assert [r["flights"] for r in resumed.history] == [per_step * i for i in range(5)]
    other = tune.TuneSpec(
        steps=4,
        batch=4,
        val_every=2,
        val_count=4,
        method=method,
        val_duration=0.5,
        lr=0.1,
        **adv,
    )
    with pytest.raises(quadjax.ValidationError, match="another run"):
        tune.tune(sc, other, checkpoint=ck, resume=True)


@pytest.mark.slow  # two scenarios' compiles; the single-scenario runs are the default check
def test_a_mixture_of_scenarios_tunes_on_both():
    s2, s3 = quadjax.build(2, duration=0.3), quadjax.build(3, duration=0.3)
    spec = tune.TuneSpec(steps=1, batch=4, val_every=1, val_count=2, val_duration=0.3)
    res = tune.tune([s2, s3], spec)
    assert res.scenarios == (2, 3) and res.history[1]["flights"] == 4


def test_the_first_step_finds_its_gradient_compiled_beside_the_validation(monkeypatch):
    """The first step's gradient is traced once, before the starting gains' validation
    sweep, and compiled in the thread beside it; the step reuses that trace and its
    executable (its arguments are the step's own), and a run's later steps trace nothing
    either."""
    events = []
    inner = tune.methods._flight_gradients_split
    compile_ = jax.stages.Lowered.compile

    def counted(*args, **kwargs):  # runs when the step is traced, not when it runs
        events.append(("trace", threading.current_thread().name))
        return inner(*args, **kwargs)

    def compiled(self, *args, **kwargs):
        events.append(("compile", threading.current_thread().name))
        return compile_(self, *args, **kwargs)

    monkeypatch.setattr(tune.methods, "_flight_gradients_split", counted)
    monkeypatch.setattr(jax.stages.Lowered, "compile", compiled)
    sc = quadjax.build(2, duration=0.3)  # a length no other test traces the step for
    spec = tune.TuneSpec(steps=3, batch=4, val_every=100, val_count=4, val_duration=0.3)
    res = quadjax.tune(sc, spec)
    # the gradient's trace first, then its compilation in the thread, and the validation's
    # in this one (the end-of-run validation reuses it)
    assert events[0] == ("trace", "MainThread"), events
    assert [e for e in events if e[0] == "trace"] == [("trace", "MainThread")], events
    assert ("compile", "quadjax-beside") in events, events
    assert ("compile", "MainThread") in events, events
    assert res.traced_s is not None and res.traced_s > 0 and res.quick_compile


def test_a_short_run_compiles_its_step_for_less():
    """The tuning step compiles with LLVM -O1 for a run of fewer gradient flight-steps than
    the threshold (steps x flights, the hardened ones included, x steps a flight), and at
    -O3 for a longer one; CMA-ES and random search have no gradient step."""
    cfg = tune.training_config(quadjax.build(2, duration=10).config)  # 10,000 steps
    limit = compiling.QUICK_COMPILE_MAX_FLIGHT_STEPS
    per_step = limit // cfg.n_steps  # flights a step at which one step reaches it
    assert not tune.driver.short_run(tune.TuneSpec(steps=4, batch=64), (cfg,))  # the issue's
    smoke = tune.training_config(quadjax.build(2, duration=0.3).config)
    assert tune.driver.short_run(tune.TuneSpec(steps=3, batch=64), (smoke,))
    assert tune.driver.short_run(tune.TuneSpec(steps=1, batch=per_step - 1), (cfg,))
    assert not tune.driver.short_run(tune.TuneSpec(steps=1, batch=per_step), (cfg,))
    assert not tune.driver.short_run(tune.TuneSpec(steps=2, batch=per_step // 2), (cfg,))
    hard = tune.TuneSpec(steps=1, batch=per_step - 1, adversary=tune.Adversary(count=1))
    assert not tune.driver.short_run(hard, (cfg,))  # its hardened flight tips it over
    two = tune.TuneSpec(steps=1, batch=per_step - 1)  # the same flights over two legs
    assert tune.driver.short_run(two, (cfg, cfg))
    assert not tune.driver.short_run(two, (cfg, tune.training_config(
        quadjax.build(2, duration=20).config)))  # fmt: skip


def test_bad_method_settings_are_refused_before_anything_flies():
    with pytest.raises(quadjax.ValidationError, match="adversarial"):
        tune.TuneSpec(method="cmaes", adversary=tune.Adversary())
    with pytest.raises(quadjax.ValidationError, match="adversary.count"):
        tune.TuneSpec(batch=4, adversary=tune.Adversary(count=5))
    with pytest.raises(quadjax.ValidationError, match="population"):
        tune.TuneSpec(batch=16, method="random", population=5)
    with pytest.raises(quadjax.ValidationError, match="method"):
        tune.TuneSpec(method="sgd")


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--resume"], "--out"),
        (["--method", "random", "--population", "5"], "--population"),
        (["--scenario", "2,4"], "--scenario"),
        (["--sigma", "0"], "--sigma"),
        (["--tail-count", "-2"], "--tail-count"),
        (["--adversarial", "--adversary-count", "99"], "--adversary-count"),
    ],
)
def test_cli_tune_bad_settings_exit_2_in_one_line(args, flag, tmp_path, capsys):
    from quadjax.app.cli import main

    out = [] if args == ["--resume"] else ["--out", str(tmp_path / "o")]
    try:
        rc = main(["tune", *args, *out])
    except SystemExit as e:  # argparse's own errors exit from the parser
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err


def test_the_adversary_raises_the_margin_within_its_ball():
    from quadjax.analysis.falsification import MARGINS
    from quadjax.analysis.sampling import draw_disturbance
    from quadjax.loop import disturbance as dist
    from quadjax.loop.closed_loop import rollout
    from quadjax.params import Saturation, as_arrays

    sc = quadjax.build(2, duration=1.0)
    cfg = sc.config.replace(record_every=0, saturation=Saturation.SMOOTH)
    params = as_arrays(sc.params)
    starts = draw_disturbance(3, np.arange(3), 0.4, 0.0, params, cfg)
    spreads = jnp.asarray([0.4, 0.4, 0.4, 0.0])
    adv = tune.Adversary(count=3, steps=3, radius=2.0)
    hard, _ = tune.adversarial.harden(params, starts, spreads, adv, ref_fn=sc.ref_fn, config=cfg)

    def margin(d):
        return np.asarray(MARGINS["divergence"].of(rollout(params, d, sc.ref_fn, cfg)[2]))

    shift = dist.norm(jax.tree_util.tree_map(jnp.subtract, hard, starts))
    assert np.all(np.asarray(shift) <= 2.0 * (1 + 1e-5))  # inside the ball around each start
    assert np.all(margin(hard) > margin(starts))  # and closer to a flip than it started
    f = np.asarray(hard.factors)
    assert np.all(np.abs(f[:3] - 1) <= 0.4 + 1e-6) and np.all(f[3] == 1)  # inside the box


@pytest.mark.slow  # resume[adversarial] flies the same path in the default set
def test_an_adversarial_run_trains_on_hardened_flights_and_screens_its_tail():
    sc = quadjax.build(2, duration=0.5)
    spec = tune.TuneSpec(steps=2, batch=4, val_every=1, val_count=4, val_duration=0.5,
                         adversary=tune.Adversary(count=2, steps=1), tail_count=6)  # fmt: skip
    res = quadjax.tune(sc, spec)
    assert res.flights == 2 * (4 + 2 * (1 + 1))  # fresh, hardened, and the ascent's flights
    screened = [r["tail_diverged"] for r in res.history[1:] if r["tail_diverged"] is not None]
    assert res.best_score == res.history[res.best_step]["val_loss"]
    assert all(n == 0 for n in screened)  # these gains lose none of the 6 tail flights


def test_noise_scale_is_unbiased_and_its_interval_covers():
    """Gaussian per-flight gradients g_i = G + N(0, Sigma) of known noise scale
    tr(Sigma) / |G|^2 = 20: the trace and |G|^2 estimates are unbiased, and the 90 %
    bootstrap interval covers the truth about 90 % of the time."""
    rng = np.random.default_rng(7)
    g_true = np.array([1.0, -2.0, 0.5, 0.0, 1.5, -1.0])
    sd = np.array([3.0, 1.0, 2.0, 4.0, 0.5, 1.0])
    sd *= np.sqrt(20 * g_true @ g_true / np.sum(sd**2))  # B_noise = 20
    reps, n = 300, 200
    est = [tune.noise_scale(g_true + sd * rng.normal(size=(n, 6)), resamples=400, seed=i)
           for i in range(reps)]  # fmt: skip
    trace, grad_sq = np.array([e.trace_cov for e in est]), np.array([e.grad_sq for e in est])
    for values, truth in ((trace, np.sum(sd**2)), (grad_sq, g_true @ g_true)):
        assert abs(values.mean() - truth) < 4 * values.std() / np.sqrt(reps), (values.mean(), truth)
    covered = np.mean([e.interval[0] <= 20 <= e.interval[1] for e in est])
    assert 0.82 <= covered <= 0.97, covered
    assert all(e.flights == n and e.level == 0.9 for e in est)
    # pure noise: no signal to estimate, the scale's interval reaches infinity
    assert tune.noise_scale(rng.normal(size=(50, 3))).interval[1] == np.inf


def test_the_best_batch_minimises_the_modelled_wall_time():
    a, b = tune.step_cost([16, 64, 256], [1.3 + 0.02 * x for x in (16, 64, 256)])
    assert np.isclose(a, 1.3) and np.isclose(b, 0.02)
    grid = np.arange(1, 4000)
    for b_noise in (5.0, 100.0, 1e3):
        best = tune.best_batch(b_noise, a, b)
        rel = tune.relative_time(grid, b_noise, a, b)
        assert abs(grid[np.argmin(rel)] - best) <= 1 and rel.min() >= 1 - 1e-12
    with pytest.raises(quadjax.ValidationError, match="step cost"):
        tune.best_batch(10.0, -1.0, 0.02)


def test_gradient_noise_refuses_bad_input_before_flying():
    sc = quadjax.build(2, duration=0.2)
    for kw, field in (({"count": 2}, "count"), ({"spec": "adam"}, "spec"),
                      ({"spec": tune.TuneSpec(names=("c9",))}, "names")):  # fmt: skip
        with pytest.raises(quadjax.ValidationError, match=field):
            tune.gradient_noise(sc, **kw)
    with pytest.raises(quadjax.ValidationError, match="grads"):
        tune.noise_scale(np.array([[1.0, np.nan]] * 4))


@pytest.mark.slow  # a gradient compile of its own; the estimator's own tests are the default check
def test_gradient_noise_is_the_scale_of_each_flights_own_gradient():
    sc = quadjax.build(2, duration=0.3)
    spec = tune.TuneSpec(names=("c1", "gamma"), base_seed=5)
    got = tune.gradient_noise(sc, spec, count=5)
    cfg = tune.training_config(sc.config)
    params = as_arrays(sc.params)
    flights = sampling.draw_disturbance(
        sampling.stream_seed(5, sampling.TRAIN_STREAM), np.arange(5), 0.4, 0.0,
        params, cfg,
    )  # fmt: skip
    lg = {n: jnp.log(getattr(params.gains, n)) for n in spec.names}

    def cost(lg, i):
        one = disturbance.take(flights, jnp.arange(i, i + 1))
        c, _ = tune.flight_costs(lg, params, one, ref_fn=sc.ref_fn, config=cfg,
                                 weights=spec.weights)  # fmt: skip
        return c[0]

    own = np.stack([np.concatenate([np.asarray(v) for v in jax.grad(cost)(lg, i).values()])
                    for i in range(5)])  # fmt: skip
    want = tune.noise_scale(own)
    assert got.flights == 5
    np.testing.assert_allclose([got.trace_cov, got.grad_sq], [want.trace_cov, want.grad_sq],
                               rtol=2e-3)  # fmt: skip


def test_the_gradient_split_over_two_devices_is_each_flights_own():
    """On two CPU devices (the CLI's layout) the flights' gradients are split over them,
    each flight's the unsplit one's to float32 rounding (XLA's classic loops round a flight's
    transcendentals by its place in the loop: :data:`quadjax.analysis.sweep.LANES`; a flight given
    another's gradient would differ by several per cent), and a run's steps keep one
    compiled step."""
    code = """
import jax, jax.numpy as jnp, numpy as np, quadjax
from quadjax.analysis import tuning as tune
from quadjax.params import as_arrays
from quadjax.analysis.sampling import TRAIN_STREAM, draw_disturbance, stream_seed
from quadjax.analysis.tuning import methods
from quadjax._base.compiling import jit
assert len(jax.devices()) == 2, jax.devices()
methods.SPLIT_MIN_FLIGHTS = 1  # split these few flights too
sc = quadjax.build(2, duration=0.2)
params, cfg = as_arrays(sc.params), tune.training_config(sc.config)
legs = (methods.Leg(params, draw_disturbance(stream_seed(0, TRAIN_STREAM), np.arange(4), 0.4,
                                             0.0, params, cfg)),)
lg = {"c1": jnp.log(params.gains.c1)}
kw = dict(ref_fns=(sc.ref_fn,), configs=(cfg,), weights=tune.LossWeights())
split = methods.flight_gradients(lg, legs, **kw)
whole = jit(methods._flight_gradients, static_argnames=tuple(kw))(lg, legs, **kw)
assert "batch" in str(split[1].sharding), split[1].sharding
for a, b in zip(jax.tree_util.tree_leaves(split), jax.tree_util.tree_leaves(whole)):
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == bool:
        np.testing.assert_array_equal(a, b)
    else:  # the loops round a share of 2 flights and a batch of 4 differently (float32)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * np.abs(b).max())
spec = tune.TuneSpec(steps=3, batch=4, names=("c1",), val_every=100, val_count=4,
                     val_duration=0.2)
tune.tune(sc, spec)
assert methods._adam_step_quick._cache_size() == 1, methods._adam_step_quick._cache_size()
print("OK")
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env.pop("JAX_PLATFORMS", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=900)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-3000:]


def test_the_flights_a_device_differentiates_in_a_step(monkeypatch):
    """A step's flights per device: split over the devices where every leg's batch divides
    into shares of at least SPLIT_MIN_FLIGHTS, the hardened flights included; and the
    threshold of the quick compilation where the process compiles its loops whole."""
    per = tune.driver.step_flights_per_device
    assert per(tune.TuneSpec(batch=64), 1, 2) == 32  # the run on two cores
    assert per(tune.TuneSpec(batch=16), 1, 2) == 16  # too small to split
    assert per(tune.TuneSpec(batch=64), 2, 2) == 32  # two legs of 32: not split
    assert per(tune.TuneSpec(batch=128), 2, 2) == 32
    assert per(tune.TuneSpec(batch=62, adversary=tune.Adversary(count=2)), 1, 2) == 32
    assert per(tune.TuneSpec(batch=65), 1, 2) == 65
    monkeypatch.setenv("XLA_FLAGS", "")
    assert not compiling.quick_compile_pays(compiling.QUICK_COMPILE_MAX_FLIGHT_STEPS)
    monkeypatch.setenv("XLA_FLAGS", compiling.step_loops_flag(32))
    assert compiling.loops_whole()
    assert compiling.quick_compile_pays(compiling.QUICK_COMPILE_MAX_FLIGHT_STEPS_WHOLE - 1)
    assert not compiling.quick_compile_pays(compiling.QUICK_COMPILE_MAX_FLIGHT_STEPS_WHOLE)
