"""The disturbance as an input (the key path bit for bit, gradients against central
differences in float64), the worst-case search (inside the ball and the box, above the
origin, reproduced by its replay) and its command."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax._base import layout
from quadjax._base.compiling import jit
from quadjax.analysis import falsification, sampling
from quadjax.app.cli import main
from quadjax.loop import disturbance as dist
from quadjax.loop.closed_loop import rollout
from quadjax.params import as_arrays

from .conftest import jit_cache_size


def _keys_and_factors(batch, spread=0.4, mass=0.1):
    idx = np.arange(batch)
    gk, _ = sampling.trajectory_keys(7, idx)
    f = sampling.sample_factors(7, idx, spread, mass)
    return gk, jnp.asarray(f.T, jnp.result_type(float))


@pytest.mark.optimized  # exact bits of the users' program
@pytest.mark.parametrize(
    "batch,realism,record_every",
    [pytest.param(64, True, 0, marks=pytest.mark.slow), (3, False, 10)],
    ids=["64-realism", "3-recorded"],
)
def test_the_key_path_and_the_drawn_disturbance_fly_the_same_bits(batch, realism, record_every):
    sc = quadjax.build(2, duration=0.35, record_every=record_every, sensor_noise=realism,
                       rotor_lag=realism)  # fmt: skip
    p = as_arrays(sc.params)
    gk, f = _keys_and_factors(batch)
    by_keys = jit(lambda p, k, f: rollout(sampling.perturb(p, f), k, sc.ref_fn, sc.config))
    given = jit(lambda p, d: rollout(p, d, sc.ref_fn, sc.config))
    d = dist.draw(gk, f, p, sc.config)
    _, s_keys, a = by_keys(p, gk, f)
    _, s_given, b = given(p, d)
    for name, x, y in zip(a._fields, a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    if record_every:
        for name, x, y in zip(s_keys._fields, s_keys, s_given, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    assert (d.sensor is not None) == realism
    if realism:  # one normal per held sample (the sensor's period over the step)
        hold = dist.sensor_hold(p, sc.config)
        assert hold == 10 and d.sensor.shape == (-(-sc.config.n_steps // hold), 6, batch)


def test_taking_flights_is_indexing_in_one_compiled_program():
    """dist.take (layout.take_last): flight i, or flights in a given order, exactly as
    indexing gives them, from one compiled program per tree of shapes, whatever the index."""
    sc = quadjax.build(2, duration=0.05, sensor_noise=True)
    p = as_arrays(sc.params)
    gk, f = _keys_and_factors(6)
    d = dist.draw(gk, f, p, sc.config)
    dist.take(d, 0)
    size = jit_cache_size(layout.take_last)
    for i in (0, 3, 5):
        one = dist.take(d, i)
        for name in ("gust_init", "gust", "sensor", "factors"):
            np.testing.assert_array_equal(np.asarray(getattr(one, name)),
                                          np.asarray(getattr(d, name))[..., i], err_msg=name)  # fmt: skip
    assert one.batch_shape == () and jit_cache_size(layout.take_last) == size
    for order in ([4, 1], [0, 5]):
        some = dist.take(d, np.asarray(order))
        np.testing.assert_array_equal(np.asarray(some.gust), np.asarray(d.gust)[..., order])
    assert jit_cache_size(layout.take_last) == size + 1  # one more for the arrays of two


def test_a_new_seed_draws_from_the_same_compiled_program():
    """The normals are drawn by one compiled program per shape: another seed's flights
    reuse it (and draw other numbers)."""
    sc = quadjax.build(2, duration=0.2, sensor_noise=True)
    p = as_arrays(sc.params)
    first = sampling.draw_disturbance(1, np.arange(3), 0.4, 0.0, p, sc.config)
    size = jit_cache_size(dist._normals)
    second = sampling.draw_disturbance(2, np.arange(3), 0.4, 0.0, p, sc.config)
    assert jit_cache_size(dist._normals) == size
    assert second.gust.shape == first.gust.shape == (sc.config.n_steps, 5, 3)
    assert second.sensor.shape == first.sensor.shape
    assert not np.array_equal(np.asarray(first.gust), np.asarray(second.gust))


def test_margin_gradients_match_central_differences_float64():
    """d margin / d (gust normals, sensor normals, factors) along random directions, on a
    short flight with gusts and sensor noise, for three margins at once."""
    names = ("pos_rms", "max_tilt", "divergence")
    with jax.enable_x64(True):
        sc = quadjax.build(2, duration=0.3, record_every=0, sensor_noise=True)
        p = as_arrays(sc.params)
        gk, f = _keys_and_factors(1)
        d = dist.take(dist.draw(gk, f, p, sc.config), 0)
        d = d._replace(gust_init=3 * d.gust_init, gust=3 * d.gust)  # a gust that matters in 0.3 s

        @jit
        def value(d):
            _, _, m = rollout(p, d, sc.ref_fn, sc.config)
            return jnp.stack([falsification.MARGINS[n].of(m) for n in names])

        jac = jit(jax.jacrev(value))(d)
        rng = np.random.default_rng(5)
        for leaf in ("gust_init", "gust", "sensor", "factors"):
            v = jnp.asarray(rng.normal(size=np.shape(getattr(d, leaf))))
            h = 1e-6
            shift = lambda t: d._replace(**{leaf: getattr(d, leaf) + t * v})  # noqa: E731, B023
            fd = np.asarray(value(shift(h)) - value(shift(-h))) / (2 * h)
            j = getattr(jac, leaf)
            ad = np.asarray(jnp.tensordot(j, v, axes=v.ndim))
            np.testing.assert_allclose(ad, fd, rtol=2e-4, atol=1e-9, err_msg=leaf)
            assert np.all(np.abs(ad) > 0), leaf  # every leaf moves every margin


def test_bad_worst_case_settings_name_the_field():
    for kw, field in (({"margin": "loss"}, "margin"), ({"beta": -1.0}, "beta"),
                      ({"budget": 10, "starts": 16}, "budget"), ({"starts": 0}, "starts"),
                      ({"inertia_spread": 1.5}, "inertia_spread")):  # fmt: skip
        with pytest.raises(quadjax.ValidationError, match=field):
            falsification.WorstCaseSpec(**kw)
    sc = quadjax.build(2, duration=0.1)
    bad = dist.zeros(as_arrays(sc.params), sc.config)._replace(gust=jnp.zeros((5, 5)))
    with pytest.raises(quadjax.ValidationError, match="disturbance.gust"):
        quadjax.simulate(sc, disturbance=bad)


@pytest.mark.parametrize("around", ["origin", "draws"])
def test_the_line_search_climbs_a_linear_margin_to_its_maximum_on_the_ball_and_box(around):
    """The ascent (gradients, trials along them, moves, projection) on a margin of closed
    form, linear in the normals and the box coordinates: a . u + c . s. Its maximum over
    ``||u - u0|| <= R`` and the box is a . u0 + R ||a|| + sum |c| (around draws, the
    best start's u0), and every flight flown (gradient or trial) lies inside both."""
    sc = quadjax.build(2, duration=0.05, record_every=0)
    p, cfg = as_arrays(sc.params), sc.config.replace(record_every=0)
    spec = falsification.WorstCaseSpec(beta=3.0, around=around, radius=2.0, budget=200,
                                       starts=4, trials=5, mass_spread=0.1)  # fmt: skip
    spreads = jnp.asarray(spec.spreads, jnp.float32)
    rng = np.random.default_rng(0)
    origin = dist.zeros(p, cfg, (spec.starts,))
    names = falsification.leaf_names(origin)
    a = {n: jnp.asarray(rng.normal(size=getattr(origin, n).shape[:-1] + (1,)), jnp.float32)
         for n in names}  # fmt: skip
    c = jnp.asarray([[1.0], [-0.5], [0.2], [-2.0]], jnp.float32)
    radius = spec.beta if around == "origin" else spec.radius
    flown = []

    def margin(u, s):
        return sum(jnp.sum((a[n] * u[n]).reshape((-1, u[n].shape[-1])), 0) for n in names) + \
            jnp.sum(c * s, 0)  # fmt: skip

    def grad_fn(u, s):
        flown.append((u, s))
        m = margin(u, s)
        g = ({n: jnp.broadcast_to(a[n], u[n].shape) for n in names}, jnp.broadcast_to(c, s.shape))
        return (jnp.sum(m), (m, jnp.zeros(m.shape, bool))), g

    def forward(d):
        u, s = {n: getattr(d, n) for n in names}, (d.factors - 1.0) / spreads[:, None]
        flown.append((u, s))
        m = margin(u, s)
        return m, jnp.zeros(m.shape, bool)

    start = {n: jnp.asarray(rng.normal(size=getattr(origin, n).shape), jnp.float32) for n in names}
    centre = None if around == "origin" else origin._replace(**start)
    u0 = {n: jnp.zeros_like(x) for n, x in start.items()} if centre is None else start
    s0 = jnp.zeros((4, spec.starts), jnp.float32)
    template = dist.zeros(p, cfg, (spec.batch,))
    ascent = falsification._Ascent(grad_fn, forward, spec, spreads, centre, template)
    best, history, _ = ascent.run(u0, s0, falsification.Progress(spec.budget, False))
    norm_a = float(np.sqrt(sum(float(jnp.sum(x**2)) for x in a.values())))
    top = float(jnp.max(margin(u0, s0))) + radius * norm_a + float(jnp.sum(jnp.abs(c)))
    assert best[2] == pytest.approx(top, rel=1e-3)
    assert history[-1]["flights"] == spec.explore_count + spec.steps * spec.step_flights <= 200
    for u, s in flown:  # flight i of a batch climbed from start i % starts
        reps = s.shape[-1] // spec.starts
        offset = {n: u[n] - (0.0 if centre is None else jnp.tile(getattr(centre, n), reps))
                  for n in names}  # fmt: skip
        assert float(jnp.max(dist.norm(origin._replace(**offset, factors=s)))) <= radius * 1.0001
        assert float(jnp.max(jnp.abs(s))) <= 1.0 + 1e-6


_TRIALS_CODE = """
import sys, numpy as np, jax, jax.numpy as jnp, quadjax
from quadjax._base.sharding import shard_last
from quadjax.analysis import falsification as F
from quadjax.loop import disturbance as dist
from quadjax.params import as_arrays
sc = quadjax.build(2, duration=0.05, record_every=0)
p, cfg = as_arrays(sc.params), sc.config.replace(record_every=0)
spec = F.WorstCaseSpec(beta=3.0, budget=200, starts=4, trials=3)
spreads = jnp.asarray(spec.spreads, jnp.float32)
origin = dist.zeros(p, cfg, (spec.starts,))
rng = np.random.default_rng(1)
two = __name__ == "__main__"  # the subprocess, on two devices
put = shard_last if two else (lambda t: t)
draw = lambda shape, scale: jnp.asarray(rng.normal(size=shape) * scale, jnp.float32)
u = put({n: draw(getattr(origin, n).shape, 0.1) for n in F.leaf_names(origin)})
g = put({n: draw(getattr(origin, n).shape, 1.0) for n in F.leaf_names(origin)})
s, g_s = put(draw((4, spec.starts), 0.5)), put(draw((4, spec.starts), 1.0))
lengths = jnp.asarray(np.outer([2.0, 1.0, 0.5], [0.3, 0.3, 1.0, 0.1]), jnp.float32)
s_t, d_t = F._trials(u, s, g, g_s, lengths, 3.0, spreads, None, dist.zeros(p, cfg, (spec.batch,)))
moved = F._move((u, s), ({n: getattr(d_t, n) for n in u}, s_t), jnp.asarray([3, -1, 9, 0]))
out = {"s_t": s_t, "gust": d_t.gust, "factors": d_t.factors, "moved": moved[0]["gust"]}
if two:
    for x in out.values():
        assert tuple(x.sharding.spec)[-1:] == ("batch",), x.sharding
    np.savez(sys.argv[1], **{k: np.asarray(v) for k, v in out.items()})
"""


def test_the_line_search_points_are_split_over_two_devices_as_on_one(tmp_path):
    """The trials' points and the moves to them come back split over the devices, as the
    forward batch flies them (each device computes its own), equal to one device's."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env.pop("JAX_PLATFORMS", None)
    path = tmp_path / "two.npz"
    subprocess.run([sys.executable, "-c", _TRIALS_CODE, str(path)], check=True, env=env,
                   timeout=600)  # fmt: skip
    one = {"__name__": "one"}
    exec(_TRIALS_CODE, one)  # this process's one device
    two = np.load(path)
    for k, v in one["out"].items():
        np.testing.assert_allclose(two[k], np.asarray(v), rtol=1e-6, atol=1e-7, err_msg=k)


@pytest.fixture(scope="module")
def small_worst_case(tmp_path_factory):
    out = tmp_path_factory.mktemp("wc") / "w"
    args = ["worst-case", "--scenario", "2", "--duration", "0.5", "--budget", "40", "--starts",
            "8", "--beta", "3", "--random", "1", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    return out, json.loads((out / "worst.json").read_text())


@pytest.mark.xdist_group("small_worst_case")  # one worker builds the fixture
def test_the_search_stays_in_the_ball_and_box_and_beats_the_origin(small_worst_case):
    out, w = small_worst_case
    assert w["margin_name"] == "max_tilt" and w["unit"] == "deg" and w["flights"] <= 40
    assert w["norm"] <= 3.0 * (1 + 1e-5)
    f = np.asarray(w["factors"])
    assert np.all(np.abs(f[:3] - 1) <= 0.4 + 1e-6) and f[3] == pytest.approx(1.0)
    nominal = quadjax.simulate(2, duration=0.5, wind=False, record_every=0)
    assert w["margin"] > float(falsification.MARGINS["max_tilt"].of(nominal.metrics))
    with np.load(out / "worst.npz") as z:
        assert set(z.files) == {"gust_init", "gust", "factors"}
        assert z["gust"].shape == (500, 5)
    rows = (out / "comparison.csv").read_text().splitlines()
    assert rows[0].startswith("method,flights") and rows[1].startswith("search,") and len(rows) == 3
    for name in ("search.png", "position.png", "attitude.png"):
        assert (out / name).exists()


@pytest.mark.xdist_group("small_worst_case")  # one worker builds the fixture
def test_replay_reproduces_the_worst_case(small_worst_case, tmp_path, capsys):
    out, w = small_worst_case
    assert main(["simulate", "--replay", str(out / "worst.npz"), "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["replay"]["margin"] == pytest.approx(w["margin"], rel=1e-6, abs=1e-9)
    assert s["replay"]["diverged"] == w["diverged"]
    assert "replay of" in capsys.readouterr().out


@pytest.mark.slow  # float64 gradients; the margin gradients' central-difference test is the default check
def test_elasticities_match_finite_differences_float64():
    """d log M / d log theta of the sensitivity against central differences of log M in
    log theta, for a plant parameter, a gain channel and the gust scale, flight by flight."""
    from quadjax.analysis import elasticities as S

    with jax.enable_x64(True):
        sc = quadjax.build(2, duration=0.4)
        spec = S.SensitivitySpec(metric="pos_rms", count=2, seed=3)
        r = S.sensitivity(sc, spec)
        n_gains = 6 * len(quadjax.Gains._fields)
        assert r["used"] == 2 and len(r["rows"]) == len(quadjax.PhysParams._fields) + n_gains + 1
        p = as_arrays(sc.params)
        cfg = sc.config.replace(record_every=0)
        gk, _ = sampling.trajectory_keys(3, np.arange(2))
        fac = jnp.asarray(sampling.sample_factors(3, np.arange(2), 0.4).T)
        d = dist.draw(gk, fac, p, cfg)

        def log_metric(p, d):
            _, _, m = rollout(p, d, sc.ref_fn, cfg)
            return np.log(np.asarray(falsification.MARGINS["pos_rms"].of(m)))

        h = 1e-5
        cases = {
            "plant.m": lambda t: (p._replace(plant=p.plant._replace(m=p.plant.m * np.exp(t))), d),
            "gains.c1[x]": lambda t: (p._replace(gains=p.gains._replace(
                c1=p.gains.c1 * np.exp(t * (np.arange(6) == 4)))), d),
            "gust scale": lambda t: (p, d._replace(gust_init=d.gust_init * np.exp(t),
                                                   gust=d.gust * np.exp(t))),
        }  # fmt: skip
        for name, at in cases.items():
            fd = (log_metric(*at(h)) - log_metric(*at(-h))) / (2 * h)
            np.testing.assert_allclose(r["per_flight"][name], fd, rtol=1e-4, atol=1e-8,
                                       err_msg=name)  # fmt: skip
        assert next(row for row in r["rows"] if row["parameter"] == "gust scale")["mean"] > 0


def test_cli_sensitivity_writes_a_ranked_table_and_a_tornado(tmp_path, capsys):
    out = tmp_path / "s"
    args = ["sensitivity", "--scenario", "2", "--duration", "0.5", "--seeds", "4", "--out",
            str(out)]  # fmt: skip
    assert main(args) == 0
    rows = (out / "sensitivity.csv").read_text().splitlines()
    n = len(quadjax.PhysParams._fields) + 6 * len(quadjax.Gains._fields) + 1  # + the gust scale
    assert rows[0] == "rank,parameter,value,elasticity_mean,elasticity_std" and len(rows) == n + 1
    means = [abs(float(r.split(",")[3])) for r in rows[1:]]
    assert means == sorted(means, reverse=True)
    assert (out / "tornado.png").exists()
    assert json.loads((out / "summary.json").read_text())["metric"] == "pos_rms"


@pytest.mark.xdist_group("small_worst_case")  # one worker builds the fixture
def test_a_new_beta_gain_seed_or_budget_does_not_recompile_the_search(small_worst_case):
    """After the command's search (0.5 s flights, 8 starts), searches with other beta, gains,
    seeds and budgets reuse its compiled gradient (short searches compile at -O1, both of
    these among them)."""
    sc = quadjax.build(2, duration=0.5)

    def compiled():
        return (jit_cache_size(falsification.margin_and_grad)
                + jit_cache_size(falsification.margin_and_grad_quick))  # fmt: skip

    before = compiled()
    for beta, c2x, seed, budget in ((2.0, 10.0, 0, 24), (4.0, 12.0, 1, 40)):
        gains = sc.params.gains._replace(c2=sc.params.gains.c2.copy())
        gains.c2[4] = c2x
        spec = falsification.WorstCaseSpec(beta=beta, budget=budget, starts=8, seed=seed)
        found = quadjax.worst_case(quadjax.build(sc, gains=gains), spec)
        assert found.norm <= beta * (1 + 1e-5) and found.flights <= budget
    assert before >= 1 and compiled() == before


@pytest.mark.xdist_group("small_worst_case")
def test_around_draws_starts_at_the_random_batchs_worst_and_stays_within_the_radius(
    small_worst_case,
):
    """Around draws: the search never does worse than the worst flight of its random batch
    (its starts are those flights as drawn), and its worst point lies within ``radius`` of
    the start it climbed from, inside the factors' box."""
    sc = quadjax.build(2, duration=0.5)
    spec = falsification.WorstCaseSpec(around="draws", radius=2.0, budget=24, starts=8, seed=2)
    found = quadjax.worst_case(sc, spec)
    assert found.push <= 2.0 * (1 + 1e-5)
    assert found.norm > 5.0  # a typical draw's norm, not a point in a small ball
    assert found.margin >= found.explore_worst - 1e-6
    f = np.asarray(found.disturbance.factors)
    assert np.all(f[:3] >= 0.6 - 1e-6) and np.all(f[:3] <= 1.4 + 1e-6)
    with pytest.raises(quadjax.ValidationError, match="around"):
        falsification.WorstCaseSpec(around="ball")


@pytest.mark.slow  # two commands in fresh processes, from an empty cache
def test_a_new_beta_seed_gains_file_or_budget_reuses_the_persistent_cache(tmp_path):
    """Two ``quadjax worst-case`` commands in fresh processes on one empty compilation cache
    (XLA's options as the users have them): the second, with another beta, seed, gains
    file and budget (the same trials), writes no new entry, so every program it ran was
    loaded: the random batch is flown in the trials' batches."""
    import os
    import subprocess
    import sys

    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_DISABLE_MOST_OPTIMIZATIONS="0")
    env.pop("XLA_FLAGS", None)
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"c2": [12.0, 12.0, 10.0, 10.0, 10.0, 10.0]}))
    base = ["worst-case", "--scenario", "2", "--duration", "0.5", "--budget", "40", "--starts",
            "8", "--trials", "2", "--random", "0"]  # fmt: skip

    def run(*extra, out):
        r = subprocess.run([sys.executable, "-m", "quadjax", *base, *extra, "--out", str(out)],
                           env=env, capture_output=True, text=True)  # fmt: skip
        assert r.returncode == 0, r.stderr
        return {p.name for p in cache.rglob("*") if p.is_file()}

    first = run("--beta", "3", "--seed", "0", out=tmp_path / "a")
    second = run(
        "--beta", "4", "--seed", "5", "--gains", str(gains), "--budget", "64", out=tmp_path / "b"
    )
    assert first and second == first
