r"""The tuning loss of one batch of flights (:mod:`quadjax.analysis.tuning`).

.. math::
    J_i = \int_{t_w}^{T} \lVert e_{pos}\rVert^2 + e_\psi^2\,dt
          + w_u \int_0^T \textstyle\sum_j (F_j - mg/4)^2\,dt + w_E\,E
          + w_\theta \int_0^T \phi^2 + \theta^2\,dt,

aggregated over the flights by the mean or by CVaR (the mean of the worst ``cvar``
fraction). :math:`t_w` is the metrics window's start (``SimConfig.t_transient``), :math:`E`
the rotor energy [J]. The tuned gains are kept positive by a log parametrisation, :math:`g =
e^{\lambda}`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.loop.closed_loop import rollout
from quadjax.loop.disturbance import Disturbance, perturb
from quadjax.params import Saturation


class LossWeights(NamedTuple):
    """The loss's weights: an energy rise of 10 J costs as much as 0.01 m^2 s of tracking;
    ``tilt`` is a robustness margin (flights that start to rock in roll and pitch cost more
    before they flip)."""

    effort: float = 1e-3  # w_u [1/(N^2 s)]
    energy: float = 1e-3  # w_E [1/J]
    tilt: float = 0.3  # w_theta [1/(rad^2 s)]


def training_config(config):
    """A flight's config as tuning flies it: no recording, and the smooth rotor saturation
    (differentiable everywhere)."""
    return config.replace(record_every=0, saturation=Saturation.SMOOTH)


def with_log_gains(gains, log_gains: dict):
    """``gains`` with the tuned ones set from their logarithms."""
    return gains._replace(**{k: jnp.exp(v) for k, v in log_gains.items()})


def flight_costs(log_gains: dict, params, flights, factors=None, *, ref_fn, config, weights):
    """The costs J_i and divergence flags of a batch of flights, differentiable in
    ``log_gains`` (the tuned gains' logarithms, shared ``(6,)`` or per flight ``(6, B)``; the
    other gains stay ``params.gains``).

    ``flights`` is either a :class:`~quadjax.loop.disturbance.Disturbance` (batch last; it holds
    its factors) or gust keys ``(B,)`` with perturbation ``factors`` ``(B, 4)``. One
    batch-last rollout (:mod:`quadjax._base.layout`)."""
    p = params._replace(gains=with_log_gains(params.gains, log_gains))
    if not isinstance(flights, Disturbance):
        assert factors is not None  # keys come with their factors
        p = perturb(p, factors.T)
    _, _, m = rollout(p, flights, ref_fn, config, remat=True)
    cost = (
        m.tracking_cost
        + weights.effort * m.effort
        + weights.energy * m.energy_j
        + weights.tilt * m.tilt_cost
    )
    return cost, m.diverged


def aggregate_weights(costs, usable, cvar: float | None):
    """Weights (..., n) that turn per-flight costs (..., n) into the loss: the mean over the
    usable flights, or CVaR: the mean of the worst ``cvar`` fraction of them."""
    n = costs.shape[-1]
    w = usable.astype(costs.dtype)
    if cvar is not None:
        k = max(1, int(np.ceil(cvar * n)))
        ranked = jnp.where(usable, costs, -jnp.inf)
        threshold = jax.lax.top_k(ranked, k)[0][..., -1:]
        w = w * (ranked >= threshold)
    return w / jnp.maximum(w.sum(axis=-1, keepdims=True), 1.0)


def global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(tree)))
