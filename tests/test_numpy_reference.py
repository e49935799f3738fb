"""The independent NumPy implementation (benchmarks/numpy_baseline.py) agrees with quadjax
on short runs, in float64."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax
from quadjax._base.compiling import jit
from quadjax.analysis.sampling import perturb, trajectory_keys
from quadjax.loop.closed_loop import rollout
from quadjax.params import as_arrays

sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))
from numpy_baseline import rollout_numpy  # noqa: E402


@pytest.mark.optimized  # the users' program against the reference
def test_numpy_reference_agrees_on_a_short_batched_run():
    n, dt = 1500, 1e-3
    factors = np.array([[1.0, 1.0, 1.0, 1.0], [1.3, 0.8, 1.1, 1.0], [0.7, 1.2, 0.9, 1.1]])
    ref = rollout_numpy(n, dt, factors, batch=3, t_window=0.75)
    with jax.enable_x64(True):
        sc = quadjax.build(1, duration=n * dt, record_every=0)
        gk, _ = trajectory_keys(0, np.arange(3))

        def batch(k, f):  # one batch-last rollout: x1 is (6, batch)
            s, _, met = rollout(perturb(as_arrays(sc.params), f.T), k, sc.ref_fn, sc.config)
            return s.plant.x1, met

        x1, m = jit(batch)(gk, jnp.asarray(factors))
        np.testing.assert_allclose(np.asarray(x1).T, ref["x1"], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(np.asarray(m.energy_j), ref["energy"], rtol=1e-9)
        np.testing.assert_allclose(np.asarray(m.rms), ref["rms"], rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(np.asarray(m.soc_final), ref["soc"], rtol=1e-9)
