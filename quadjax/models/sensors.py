r"""Measurement noise on the pose the observer sees (``SimConfig.sensor_noise``).

The observer's measurement is :math:`y_k = x_1(t_k) + \sigma \odot n_k` with
:math:`n_k \sim \mathcal N(0, I_6)` and the per-channel standard deviations
:math:`\sigma` of ``Params.realism.sensor_std`` (subsystem order phi, theta, psi [rad], z, x,
y [m]; the cited defaults are :data:`quadjax.params.SENSOR_STD_TYPICAL`). The metrics and the
recorded pose stay the true ones.

Resolution: the noise is drawn at the sensor's rate and held between samples: a pose
estimate arrives every ``Params.realism.sensor_period`` (default 0.01 s, 100 Hz, as motion
capture and visual-inertial odometry deliver), rounded to a whole number h of steps (at least
one), and its error stays until the next. The channels are independent. Held noise matters:
white noise drawn at every 1 ms step would average out in the observer (its error variance
scales with the noise's spectral density, std^2 x the hold), so a 100 Hz estimate's error
reaches the loop with 10 times the variance. Like the gust, step k's normals of a trajectory
are a pure function of (seed, index, k // h): the counter stream
:func:`quadjax._base.rng.counter_normals` of the trajectory's sensor key ``fold_in(gust key, 2)``
(the gust filter uses ``fold_in(., 0)`` and ``fold_in(., 1)``), so a flight measures the same
noise alone, in a sweep chunk of any size, or in a tuning batch.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from quadjax._base import rng

N_CHANNELS = 6


def noise_keys(key):
    """The trajectories' sensor-noise keys ``fold_in(key, 2)`` (batch shape ``key.shape``)."""
    return rng.fold_in(key, 2)


def hold_steps(period, dt):
    """Steps a noise sample is held: ``round(period / dt)``, at least 1 (int32)."""
    return jnp.maximum(1, jnp.round(period / dt)).astype(jnp.int32)


def block_noise(keys, k0, n: int, hold: Any = 1, dtype=None):
    """The unit normals (n, 6, *batch) of steps ``k0 .. k0 + n - 1``, each sample held for
    ``hold`` steps (:func:`hold_steps`; shared, or with the batch's trailing shape)."""
    return rng.block_normals(keys, k0, n, N_CHANNELS, dtype, hold)


def measure(pose, std, noise):
    """The measured pose ``pose + std * noise`` (6, *batch)."""
    return pose + std * noise
