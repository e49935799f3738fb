r"""How many flights a tuning step should fly: the gradient noise scale, and the batch that
reaches a given loss in the least wall time.

A step's gradient is the mean of B per-flight gradients :math:`g_i` (each flight's own:
the log-gains are copied to every flight, :func:`~quadjax.analysis.tuning.methods.flight_gradients`).
With :math:`G` the expected gradient and :math:`\Sigma` the covariance of one flight's,
the batch gradient's noise is :math:`\operatorname{tr}\Sigma / B` against a signal
:math:`|G|^2`. McCandlish, Kaplan, Amodei et al. (2018, *An empirical model of large-batch
training*, arXiv:1812.06162) call

.. math::  B_{noise} = \operatorname{tr}\Sigma / |G|^2

the noise scale: below it a step mostly follows the noise, far above it a larger batch
buys little. Their model of the steps S to a given loss, :math:`S = S_{min}(1 + B_{noise} /
B)`, and a step time linear in the batch, :math:`t(B) = a + bB` (a fixed cost per step,
the compiled loop's, and a cost per flight), give a wall time

.. math::  T(B) = S_{min}\,(1 + B_{noise}/B)\,(a + bB),

least at :math:`B^* = \sqrt{a\,B_{noise}/b}`. The model is for plain SGD; adam's
per-coordinate scaling and the global-norm clip change the constants, not the trade-off,
and it is read here as an order of magnitude (the tuning default rounds it to a power of
two; ``benchmarks/tune_batch.py`` measures both inputs).

:func:`noise_scale` estimates :math:`B_{noise}` from n per-flight gradients: the sample
covariance's trace (unbiased) over the unbiased :math:`|\bar g|^2 - \operatorname{tr}
\hat\Sigma / n`, with a percentile bootstrap interval over the flights. The estimate needs
n well above :math:`B_{noise}`; where the signal's estimate is not positive the noise scale
is reported as infinite.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from quadjax._base.validation import check_count, check_range, fail
from quadjax.analysis.sampling import TRAIN_STREAM, draw_disturbance, stream_seed
from quadjax.analysis.tuning.driver import TuneSpec
from quadjax.analysis.tuning.loss import training_config
from quadjax.analysis.tuning.methods import Leg, flight_gradients
from quadjax.loop.scenarios import Scenario
from quadjax.models.controllers import get_controller
from quadjax.params import as_arrays


@dataclasses.dataclass(frozen=True)
class NoiseScale:
    """The gradient noise scale of one batch of per-flight gradients."""

    b_noise: float  # tr(Sigma) / |G|^2 [flights] (inf where |G|^2's estimate is not positive)
    interval: tuple  # (low, high): the bootstrap percentile interval of b_noise
    level: float  # the interval's level
    trace_cov: float  # tr(Sigma): one flight's gradient variance, summed over the gains
    grad_sq: float  # |G|^2, unbiased
    flights: int  # the usable flights it is estimated from


def _estimate(mean, second, n):
    """(tr Sigma, |G|^2, B_noise) from the mean (..., d) and mean square (..., d) of n
    gradients: the unbiased sample variance summed, and the unbiased squared norm."""
    trace = np.sum(second - mean**2, axis=-1) * n / (n - 1)
    grad_sq = np.sum(mean**2, axis=-1) - trace / n
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(grad_sq > 0, trace / grad_sq, np.inf)
    return trace, grad_sq, b


def noise_scale(grads, *, level: float = 0.9, resamples: int = 2000, seed: int = 0) -> NoiseScale:
    """The noise scale of per-flight gradients ``grads`` (n, d), n >= 3, finite; the
    interval resamples the flights ``resamples`` times."""
    g = np.asarray(grads, np.float64)
    if g.ndim != 2 or g.shape[0] < 3 or not np.all(np.isfinite(g)):
        fail("grads", f"array of shape {g.shape}", "an (n, d) array of finite per-flight "
             "gradients with n >= 3")  # fmt: skip
    level = check_range("level", level, 0.0, 1.0, lo_open=True)
    resamples = check_count("resamples", resamples)
    n = g.shape[0]
    trace, grad_sq, b = _estimate(g.mean(0), (g**2).mean(0), n)
    counts = np.random.default_rng(seed).multinomial(n, np.full(n, 1.0 / n), size=resamples)
    _, _, boot = _estimate(counts @ g / n, counts @ g**2 / n, n)
    # order statistics, not interpolation: an infinite replicate sorts last and stays inf
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return NoiseScale(float(b), (float(lo), float(hi)), level, float(trace), float(grad_sq), n)


def first_flights(scenario: Scenario, spec: TuneSpec | None = None, count: int = 128):
    """``(log_gains, legs, static)``: the arguments of
    :func:`~quadjax.analysis.tuning.methods.flight_gradients` for ``count`` flights of the draws that
    ``tune(scenario, spec)`` flies first (``spec`` default ``TuneSpec()``: its base seed,
    inertia spread, loss weights and tuned gains ``spec.names``, default the controller's
    tunable ones), at ``scenario``'s gains."""
    if not isinstance(scenario, Scenario):
        fail("scenario", scenario, "a quadjax Scenario")
    spec = TuneSpec() if spec is None else spec
    if not isinstance(spec, TuneSpec):
        fail("spec", spec, "a quadjax.TuneSpec")
    count = check_count("count", count)
    controller = get_controller(scenario.config.controller)
    names = spec.names or controller.tunable
    for n in names:
        if n not in controller.gains._fields:
            fail("names", n, f"gain names of the {controller.name} controller")
    params = as_arrays(scenario.params)
    config = training_config(scenario.config)
    flights = draw_disturbance(stream_seed(spec.base_seed, TRAIN_STREAM), np.arange(count),
                               spec.inertia_spread, 0.0, params, config)  # fmt: skip
    log_gains = {n: jnp.log(getattr(params.gains, n)) for n in names}
    static = {"ref_fns": (scenario.ref_fn,), "configs": (config,), "weights": spec.weights}
    return log_gains, (Leg(params, flights),), static


def gradient_noise(
    scenario: Scenario, spec: TuneSpec | None = None, *, count: int = 128, level: float = 0.9
) -> NoiseScale:
    """The noise scale of the tuning gradient at ``scenario``'s gains over
    :func:`first_flights` (``count`` >= 3 of them), the gradient in the gains' logarithms
    as adam sees it. Diverged flights, and those with a non-finite cost or gradient, are
    left out, as a tuning step leaves them out."""
    if check_count("count", count) < 3:
        fail("count", count, "at least 3 flights")
    log_gains, legs, static = first_flights(scenario, spec, count)
    grads, _, _, usable = flight_gradients(log_gains, legs, **static)
    usable = np.asarray(usable)
    if usable.sum() < 3:
        fail("scenario", f"{int(usable.sum())} usable flights of {count}", "at least 3 "
             "flights that neither diverge nor give a non-finite gradient")  # fmt: skip
    g = np.concatenate([np.asarray(grads[n]).reshape(-1, count) for n in log_gains]).T  # (B, d)
    return noise_scale(g[usable], level=level)


def step_cost(batches, seconds) -> tuple:
    """(a, b): the least-squares line t = a + b B through measured step times."""
    b, a = np.polyfit(np.asarray(batches, np.float64), np.asarray(seconds, np.float64), 1)
    return float(a), float(b)


def best_batch(b_noise: float, fixed_s: float, per_flight_s: float) -> float:
    """The batch that reaches a given loss in the least wall time, sqrt(a B_noise / b), for
    a step time a + b B (see the module's docstring)."""
    if not (fixed_s > 0 and per_flight_s > 0 and b_noise > 0):
        fail("step cost", (b_noise, fixed_s, per_flight_s), "positive b_noise, a and b")
    return float(np.sqrt(b_noise * fixed_s / per_flight_s))


def relative_time(batch, b_noise: float, fixed_s: float, per_flight_s: float):
    """T(B) / T(B*): the model's wall time to a given loss, relative to its least."""

    def wall(x):
        return (1 + b_noise / x) * (fixed_s + per_flight_s * x)

    return wall(np.asarray(batch, np.float64)) / wall(best_batch(b_noise, fixed_s, per_flight_s))
