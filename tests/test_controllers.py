"""Every controller behind the interface: hover, scenario-1 tracking, no recompilation on a
gain change, float64 gradients against central differences, batched row = single flight."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax._base.compiling import jit
from quadjax.analysis import sampling
from quadjax.analysis.sweep import COLUMNS, SweepSpec
from quadjax.loop.closed_loop import rollout, rollout_jit
from quadjax.models import reference
from quadjax.models.controllers import CONTROLLERS
from quadjax.params import Saturation, as_arrays

from .conftest import jit_cache_size

NAMES = list(CONTROLLERS)


@pytest.mark.parametrize("name", NAMES)
def test_holds_a_hover(name):
    """From rest at the reference, with an exact observer start, each controller settles
    into the hover and holds it: the pose stays put and every rotor carries m g / 4. (The
    AFBC has no gravity model: it sags about 20 cm until its fuzzy weights have learnt the
    hover thrust, and keeps the 1 cm offset of its sigma-modification leak.)"""
    sc = quadjax.get_scenario(1)
    ic = sc.params.init._replace(x1hat=sc.params.init.x1)
    sc = sc.replace(ref_fn=reference.hover,
                    params=sc.params._replace(reference=reference.HoverParams(z=1.0), init=ic))  # fmt: skip
    duration = 30.0 if name == "afbc" else 8.0
    s = quadjax.simulate(sc, duration=duration, controller=name).arrays()
    tail = s["t"] > duration - 5.0
    assert np.abs(s["pos"][tail] - [0.0, 0.0, 1.0]).max() < 0.02
    assert np.abs(s["att"][tail]).max() < 1e-3
    assert np.abs(s["vel"][tail]).max() < 5e-3
    assert np.abs(s["forces"][tail] / (0.486 * 9.81 / 4) - 1).max() < 0.01


@pytest.mark.parametrize("name", NAMES)
def test_tracks_scenario1(name):
    """The circle of scenario 1 (20 s): within 5 cm on every axis after the 10 s transient,
    rotor forces within [0, 8] N, the vehicle never tilted past 20 deg."""
    m = quadjax.simulate(1, duration=20.0, controller=name, record_every=0).metrics
    assert not m.diverged
    assert np.all(np.asarray(m.max_abs_err[:3]) < 0.05), np.asarray(m.max_abs_err)
    assert 0.0 <= m.force_min_n and m.force_max_n <= 8.0
    assert max(m.max_roll_deg, m.max_pitch_deg) < 20


@pytest.mark.parametrize("name", NAMES)
def test_a_gain_change_does_not_recompile(name):
    quadjax.simulate(1, duration=0.2, controller=name)
    n = jit_cache_size(rollout_jit)
    gains = CONTROLLERS[name].gains()
    scaled = {k: np.asarray(v) * 1.1 for k, v in gains._asdict().items()}
    quadjax.simulate(1, duration=0.2, controller=name, gains=scaled, seed=2)
    assert jit_cache_size(rollout_jit) == n


@pytest.mark.parametrize(  # the AFBC by default; the baselines' float64 gradients with -m slow
    "name", [n if n == "afbc" else pytest.param(n, marks=pytest.mark.slow) for n in NAMES]
)
def test_gradient_matches_central_differences_float64(name):
    """d(cost)/d(log gains) of a 0.25 s flight (smooth saturation) against central
    differences along random directions, in float64."""
    ctrl = CONTROLLERS[name]
    with jax.enable_x64(True):
        sc = quadjax.build(1, duration=0.25, record_every=0, saturation=Saturation.SMOOTH,
                           controller=name)  # fmt: skip
        params = as_arrays(sc.params, jnp.float64)
        names = [n for n in ctrl.tunable if np.all(np.asarray(getattr(params.gains, n)) > 0)]
        x0 = {n: jnp.log(getattr(params.gains, n)) for n in names}

        def cost(lg):
            p = params._replace(
                gains=params.gains._replace(**{k: jnp.exp(v) for k, v in lg.items()})
            )
            _, _, m = rollout(p, jax.random.key(0), sc.ref_fn, sc.config)
            return m.tracking_cost + 1e-4 * m.effort + 1e-4 * m.energy_j

        grad, cost = jit(jax.grad(cost))(x0), jit(cost)
        flat = jnp.concatenate([grad[n].reshape(-1) for n in names])
        assert bool(jnp.all(jnp.isfinite(flat))) and float(jnp.abs(flat).max()) > 0
        rng = np.random.default_rng(1)
        for _ in range(2):
            v = {n: jnp.asarray(rng.normal(size=x0[n].shape)) for n in names}
            h = 1e-5
            plus = {n: x0[n] + h * v[n] for n in names}
            minus = {n: x0[n] - h * v[n] for n in names}
            fd = (cost(plus) - cost(minus)) / (2 * h)
            ad = sum(jnp.vdot(grad[n], v[n]) for n in names)
            assert abs(float(ad - fd)) <= 1e-5 * abs(float(fd)) + 1e-10, (float(ad), float(fd))


@pytest.mark.parametrize("name", NAMES)
def test_batched_sweep_row_equals_the_single_flight(name):
    sc = quadjax.build(2, duration=0.6, controller=name)
    spec = SweepSpec(6, 0.4, base_seed=5)
    table = quadjax.run_sweep(sc, spec, chunk=6).table
    i = 4
    gk, _ = sampling.trajectory_keys(5, [i])
    f = sampling.sample_factors(5, [i], 0.4)[0]
    p = sampling.perturb(as_arrays(sc.params), jnp.asarray(f, jnp.float32))
    _, _, m = rollout_jit(p, gk[0], sc.ref_fn, sc.config.replace(record_every=0))
    col = {c: k for k, c in enumerate(COLUMNS)}
    for metric in ("rms_x", "rms_y", "rms_z", "energy_j", "max_pos_err"):
        np.testing.assert_allclose(table[i, col[metric]], float(getattr(m, metric)), rtol=1e-4)


def test_a_gains_file_is_checked_against_the_chosen_controller(tmp_path):
    f = tmp_path / "g.json"
    f.write_text('{"c1": [1, 1, 1, 1, 1, 1]}')  # an AFBC gain
    with pytest.raises(quadjax.ValidationError) as e:
        quadjax.load_gains(f, "pid")
    assert "'c1'" in str(e.value) and "pid" in str(e.value) and "kp" in str(e.value)
    f.write_text('{"kp": [100, 100, 50, 10, 10, 10]}')
    g = quadjax.load_gains(f, "pid")
    assert g.kp[0] == 100 and g.kd[0] == CONTROLLERS["pid"].gains().kd[0]
