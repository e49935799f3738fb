r"""Gain tuning through whole flights: gradients (optax adam), CMA-ES (evosax) or random
search, at an equal budget of flights per step; optionally adversarial, with a tail screen.

The package, one job per module:

- :mod:`~quadjax.analysis.tuning.loss`: the per-flight cost J_i and its aggregation (mean or CVaR);
- :mod:`~quadjax.analysis.tuning.ordering`: the penalty that keeps the observer faster than the loop;
- :mod:`~quadjax.analysis.tuning.methods`: adam, CMA-ES and random search as pure
  ``init / step / current`` triples with explicit state;
- :mod:`~quadjax.analysis.tuning.adversarial`: hardened training flights (``TuneSpec.adversary``);
- :mod:`~quadjax.analysis.tuning.validation`: the held-out score and the tail screen;
- :mod:`~quadjax.analysis.tuning.checkpoint`: save and resume;
- :mod:`~quadjax.analysis.tuning.noise`: the gradient noise scale and the batch it calls for;
- :mod:`~quadjax.analysis.tuning.driver`: :class:`TuneSpec`, :func:`tune`, :class:`TuneResult`.

The tuned gains (by default the controller's ``tunable`` ones: the AFBC's ``c1, c2, gamma,
k1, k2``, each an array of 6) are kept positive by a log parametrisation. Each step draws
fresh gust seeds and inertia factors (uniform in :math:`[1 - F, 1 + F]`) from every scenario
of the tuning set (``--scenario 2,3`` tunes on their mixture) and minimises the aggregated
cost plus the ordering penalty. The gains with the best validation score (that pass the tail
screen when it is on) are returned. With a checkpoint, the state of the method, the history
and the best point are saved after every step, and a resumed run ends where an uninterrupted
one would (every step's draws and candidates are a function of the base seed and the step).
"""

from quadjax.analysis.tuning.adversarial import Adversary
from quadjax.analysis.tuning.checkpoint import CHECKPOINT
from quadjax.analysis.tuning.driver import METHODS, TuneResult, TuneSpec, tune
from quadjax.analysis.tuning.loss import (
    LossWeights,
    aggregate_weights,
    flight_costs,
    training_config,
)
from quadjax.analysis.tuning.noise import (
    NoiseScale,
    best_batch,
    first_flights,
    gradient_noise,
    noise_scale,
    relative_time,
    step_cost,
)
from quadjax.analysis.tuning.ordering import ORDER_SLACK, ORDER_WEIGHT, order_penalty, order_ratios
from quadjax.analysis.tuning.validation import TAIL_COUNT, validation_score

__all__ = [
    "CHECKPOINT", "METHODS", "TAIL_COUNT", "ORDER_SLACK", "ORDER_WEIGHT", "Adversary", "LossWeights",
    "NoiseScale", "TuneResult", "TuneSpec", "aggregate_weights", "best_batch", "first_flights",
    "flight_costs",
    "gradient_noise", "noise_scale", "order_penalty", "order_ratios", "relative_time",
    "step_cost", "training_config", "tune", "validation_score",
]  # fmt: skip
