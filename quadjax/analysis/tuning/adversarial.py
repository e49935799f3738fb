r"""Adversarial training flights: the batch's worst flights, made worse by gradient.

With ``TuneSpec.adversary``, every adam step trains on the step's fresh draws plus
``adversary.count`` hardened flights per scenario (2 by default). They start from the worst
flights of the previous step's batch (by their cost J; at the first step, the first draws),
and climb ``adversary.steps`` steps of projected gradient ascent on a failure margin of
:mod:`quadjax.analysis.falsification` (default ``divergence``, the smooth distance to a flip), at
the current gains:

- the flight's standard normals (gust and sensor) move along the normalised gradient, by
  ``2 radius / steps`` a step, and are projected back into the ball of radius ``radius``
  around where they started: the shift :math:`\delta` has :math:`\lVert\delta\rVert \le
  r`, so a hardened flight is about as likely, relative to its start, as a standard-normal
  excursion of ``r`` (3: a one-in-a-thousand push in the direction that hurts most);
- the inertia factors climb inside the sweep's box (half a half-width a step).

This is the min-max of adversarial training: the tuner minimises its loss over flights that
the adversary has just made as bad as it can within the ball. Hardened flights pass
through the loss like any other (a flight that diverges is left out of the gradient, as in
:func:`quadjax.analysis.tuning.methods.adam`), and their draws are saved in the checkpoint so that a
resumed run is the same run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.validation import Spec, check_count, check_range, fail, spec_field
from quadjax.analysis.falsification import MARGINS, leaf_names, margin_and_grad, normalised
from quadjax.loop import disturbance as dist


@dataclasses.dataclass(frozen=True)
class Adversary(Spec):
    """How the hardened flights of an adversarial tuning step are made (validated)."""

    # 2 of a batch of 16: on two held-out sets of 2,000 harsh flights, 2 kept 37 % of the
    # paper's rms cut and 4 kept 30 %, neither losing a flight (docs/robustness.md)
    count: int = spec_field(2, "hardened flights per scenario and step", flag="--adversary-count")
    steps: int = spec_field(
        3, "gradient-ascent steps per hardened flight", flag="--adversary-steps"
    )
    radius: float = spec_field(
        3.0,
        "ball of the hardened normals' shift, in standard deviations",
        flag="--adversary-radius",
    )
    margin: str = spec_field(
        "divergence",
        "the failure margin the hardened flights climb",
        flag="--adversary-margin",
        choices=tuple(MARGINS),
    )

    def __post_init__(self):
        self._check("count", check_count, 4096, field="adversary.count")
        self._check("steps", check_count, 100, " (each a gradient flight per hardened flight)",
                    field="adversary.steps")  # fmt: skip
        self._check("radius", check_range, 0.0, 100.0, lo_open=True, field="adversary.radius")
        if self.margin not in MARGINS:
            fail("adversary.margin", self.margin, f"one of {', '.join(MARGINS)}")


def harden(params, starts: dist.Disturbance, spreads, adversary: Adversary, *, ref_fn, config):
    """The hardened flights grown from ``starts`` (batch ``(k,)``) at ``params`` (the current
    gains): see the module docstring. Returns the hardened disturbance and its margins."""
    leaves = leaf_names(starts)
    u0 = {n: getattr(starts, n) for n in leaves}
    half = jnp.maximum(spreads[:, None], 1e-30)
    s0 = jnp.where(spreads[:, None] > 0, (starts.factors - 1.0) / half, 0.0)
    u, s = u0, s0
    lr = 2.0 * adversary.radius / adversary.steps
    margin = None
    for _ in range(adversary.steps):
        (_, (margin, _)), (g_u, g_s) = margin_and_grad(
            u, s, params, spreads, starts, ref_fn=ref_fn, config=config, name=adversary.margin
        )
        g_u = jax.tree_util.tree_map(jnp.nan_to_num, g_u)  # a flight gone non-finite stays put
        g_s = jnp.nan_to_num(g_s)
        unit = normalised(g_u)
        shift = {n: u[n] + lr * unit[n] - u0[n] for n in leaves}
        size = dist.norm(starts._replace(**shift))
        scale = jnp.minimum(1.0, adversary.radius / jnp.maximum(size, 1e-30))
        u = {n: u0[n] + scale * shift[n] for n in leaves}
        step_s = 0.5 * g_s / jnp.maximum(jnp.max(jnp.abs(g_s), axis=0, keepdims=True), 1e-30)
        s = jnp.clip(s + step_s, -1.0, 1.0)
    hardened = starts._replace(**u, factors=1.0 + spreads[:, None] * s)
    return hardened, margin


def worst_starts(flights: dist.Disturbance, costs, count: int) -> dist.Disturbance:
    """The ``count`` flights of ``flights`` with the highest cost (NaN, a flight left out of
    the loss, counts as the highest), as the next step's starts."""
    c = np.where(np.isfinite(costs), costs, np.inf)
    top = np.argsort(-c, kind="stable")[:count]
    return dist.take(flights, jnp.asarray(top))


def concat(a: dist.Disturbance, b: dist.Disturbance) -> dist.Disturbance:
    """Two batches (one batch axis each) as one."""
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y], axis=-1), a, b)
