r"""The tuning methods, each pure, in the manner of optax and evosax: a :class:`Method` is
``init(x0, key) -> state``, ``step(state, key, problem) -> (state, StepInfo)`` and
``current(state) -> log-gains``, with the state passed explicitly (a pytree, so that a
checkpoint is its leaves). Every method simulates ``batch`` flights per step.

- :func:`adam`: one gradient step on the batch's loss. Gradients are per flight: the
  log-gains are copied to every flight (6, B), so column i of the gradient of sum J_i is
  flight i's own. Diverged flights are left out by selection, not multiplication, so a NaN
  cannot leak into the others. On several devices (the CLI makes a CPU's cores its
  devices) a batch of at least :data:`SPLIT_MIN_FLIGHTS` flights per device is split over
  them, each device differentiating its own flights. The rollout is differentiated with
  the smooth rotor saturation and ``jax.checkpoint`` around every block of 100 steps. Adam
  with global-norm clipping at 1 and NaN gradients zeroed, ``lr = 0.05`` on the log-gains
  (about 5 % per step).
- :func:`cmaes`: one generation of evosax's CMA-ES on the log-gains (initial step ``sigma =
  0.3``, about 35 %). ``population`` candidates (default ``batch // 2``) each fly the same
  ``batch // population`` draws (common random numbers): with one draw per candidate the
  ranking would mostly rank the draws, since at the paper's gains the draw-to-draw spread of
  a 10 s flight's cost is as large as the gain effects that matter. Eight candidates on two
  draws keep the population near CMA-ES's default :math:`4 + 3\ln n`. The current gains are
  the distribution's mean.
- :func:`random_search`: the same candidates-by-draws split, with log-gains drawn around the
  starting point (normal, ``sigma`` in the log); the current gains are the best seen.

A candidate's fitness (cmaes, random) is its loss over its draws (mean or CVaR) plus the
ordering penalty, and ``DIVERGED_COST`` for each diverged flight.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import layout
from quadjax._base.compiling import jit, quick_compile_options
from quadjax._base.sharding import device_mesh
from quadjax._base.validation import ValidationError
from quadjax.analysis.tuning.loss import (
    aggregate_weights,
    flight_costs,
    global_norm,
    with_log_gains,
)
from quadjax.analysis.tuning.ordering import order_penalty
from quadjax.loop import disturbance as dist

if TYPE_CHECKING:
    import optax  # loaded by the first optimiser made (_optimizer), not at import

DIVERGED_COST = 10.0  # added to a candidate's fitness per diverged flight (cmaes, random)


class Leg(NamedTuple):
    """One scenario of the tuning set, as a step flies it."""

    params: Any  # the scenario's params (arrays)
    flights: dist.Disturbance  # the step's draws, batch last (B_j,)


class Problem(NamedTuple):
    """What one step optimises: the legs' flights, the ordering bound and the static parts
    (hashable: the references, the configs, the loss weights and the CVaR fraction)."""

    legs: tuple
    bound: Any  # (6,) the ordering's bound (NumPy from the driver)
    ref_fns: tuple
    configs: tuple
    weights: Any
    cvar: float | None

    @property
    def static(self) -> dict:
        return {"ref_fns": self.ref_fns, "configs": self.configs, "weights": self.weights,
                "cvar": self.cvar}  # fmt: skip


class StepInfo(NamedTuple):
    loss: float  # the step's training loss (adam) or mean fitness (cmaes, random)
    grad_norm: float | None  # adam only
    diverged: int  # flights of the step that diverged
    costs: np.ndarray | None  # adam: every flight's cost J_i (NaN where unusable)


class Method(NamedTuple):
    name: str
    init: Callable  # init(x0, key) -> state
    step: Callable  # step(state, key, problem) -> (state, StepInfo)
    current: Callable  # current(state) -> log-gains dict
    # prepare(state, problem): trace and lower the program of a step from ``state`` on
    # ``problem``, flying nothing, and return the call that compiles it, so that the step
    # finds it ready (adam); or None
    prepare: Callable | None = None


def _costs(per_flight, legs, *, ref_fns, configs, weights):
    """Costs and divergence flags of every leg's flights, concatenated; ``per_flight`` is one
    dict of (6, B_j) log-gains per leg."""
    out = [
        flight_costs(lg, leg.params, leg.flights, ref_fn=r, config=c, weights=weights)
        for lg, leg, r, c in zip(per_flight, legs, ref_fns, configs, strict=True)
    ]
    return jnp.concatenate([o[0] for o in out]), jnp.concatenate([o[1] for o in out])


def _flight_gradients(log_gains, legs, *, ref_fns, configs, weights):
    """Every flight's own gradient of its cost (dict of (6, B) leaves, the legs' flights
    concatenated), with the costs, the divergence flags and which flights are usable
    (healthy, with finite cost and gradient)."""
    per_flight = [
        {k: layout.broadcast(v, leg.flights.batch_shape) for k, v in log_gains.items()}
        for leg in legs
    ]

    def total(pf):
        costs, diverged = _costs(pf, legs, ref_fns=ref_fns, configs=configs, weights=weights)
        return jnp.sum(costs), (costs, diverged)

    grads, (costs, diverged) = jax.grad(total, has_aux=True)(per_flight)
    grads = jax.tree_util.tree_map(lambda *g: jnp.concatenate(g, axis=-1), *grads)  # (6, B)
    finite = jnp.stack(
        [jnp.all(jnp.isfinite(g), axis=0) for g in jax.tree_util.tree_leaves(grads)]
    ).all(axis=0)
    return grads, costs, diverged, ~diverged & finite & jnp.isfinite(costs)


#: Flights per device below which a tuning step is not split over the devices: each device
#: pays the step's fixed cost, so a small batch runs faster on one. Measured on 2 CPU cores,
#: scenario 2 at 10 s: 1.67 s + 37 ms per flight on one device, 1.93 s + 22.7 ms split over
#: two, even at about 18 flights (``benchmarks/tune_batch.py``, docs/performance.md#tune-batch).
SPLIT_MIN_FLIGHTS = 32


def splits_over(sizes, n_devices: int) -> bool:
    """Whether a step whose legs fly ``sizes`` flights is split over ``n_devices``: each
    leg's batch divides into shares of at least :data:`SPLIT_MIN_FLIGHTS`."""
    return n_devices > 1 and all(
        b % n_devices == 0 and b // n_devices >= SPLIT_MIN_FLIGHTS for b in sizes
    )


def _split_devices(legs):
    """The local devices a step over ``legs`` is split over, or None (see
    :func:`_flight_gradients_split`)."""
    devices = jax.local_devices()
    sizes = [leg.flights.batch_shape[-1] for leg in legs]
    return devices if splits_over(sizes, len(devices)) else None


def _flight_gradients_split(log_gains, legs, *, ref_fns, configs, weights):
    """:func:`_flight_gradients` with every leg's flights split over the local devices
    (``shard_map``: each device flies and differentiates its own share, with no exchange
    inside the flight), where every leg's batch divides the device count into shares of at
    least :data:`SPLIT_MIN_FLIGHTS`; otherwise (one device, a small batch, a batch that does
    not divide) the same function unsplit. A flight's gradient, cost and flags are its own
    either way. The split moves them only in their last float32 bits, as the loops that
    :mod:`quadjax._base.compiling` selects round a flight's transcendentals by its place in the
    loop (:data:`quadjax.analysis.sweep.LANES`), and the order of the batch's sums after it."""
    devices = _split_devices(legs)
    if devices is None:
        return _flight_gradients(log_gains, legs, ref_fns=ref_fns, configs=configs,
                                 weights=weights)  # fmt: skip
    P = jax.sharding.PartitionSpec
    last = lambda x: P(*([None] * (jnp.ndim(x) - 1)), "batch")  # noqa: E731
    legs_spec = tuple(
        Leg(jax.tree_util.tree_map(lambda _: P(), leg.params), jax.tree_util.tree_map(last, leg.flights))
        for leg in legs
    )  # fmt: skip
    fn = jax.shard_map(
        functools.partial(_flight_gradients, ref_fns=ref_fns, configs=configs, weights=weights),
        mesh=device_mesh(devices),
        in_specs=(jax.tree_util.tree_map(lambda _: P(), log_gains), legs_spec),
        out_specs=({k: P(None, "batch") for k in log_gains}, P("batch"), P("batch"), P("batch")),
        check_vma=False,
    )
    return fn(log_gains, legs)


def _replicated(tree, legs):
    """``tree`` on every device a step over ``legs`` is split over (unchanged where it is
    not split): the placement the split gradient's outputs come back with, so that a step's
    inputs never change it."""
    devices = _split_devices(legs)
    if devices is None:
        return tree
    return jax.device_put(
        tree, jax.sharding.NamedSharding(device_mesh(devices), jax.sharding.PartitionSpec())
    )


#: The per-flight gradients alone, compiled (:mod:`~quadjax.analysis.tuning.noise`).
flight_gradients = jit(_flight_gradients_split, static_argnames=("ref_fns", "configs", "weights"))


def _adam_update(log_gains, opt_state, legs, bound, *, ref_fns, configs, weights, cvar, opt):
    """One adam step on the batch's loss, from the flights' own gradients."""
    grads, costs, diverged, usable = _flight_gradients_split(
        log_gains, legs, ref_fns=ref_fns, configs=configs, weights=weights
    )
    w = aggregate_weights(costs, usable, cvar)
    grad = jax.tree_util.tree_map(lambda g: jnp.sum(w * jnp.where(usable, g, 0.0), axis=-1), grads)
    base = legs[0].params.gains
    pen, pen_grad = jax.value_and_grad(lambda lg: order_penalty(with_log_gains(base, lg), bound))(
        log_gains
    )
    grad = jax.tree_util.tree_map(jnp.add, grad, pen_grad)
    loss = jnp.sum(w * jnp.where(usable, costs, 0.0)) + pen
    updates, opt_state = opt.update(grad, opt_state, log_gains)
    import optax  # already loaded: opt is one of _optimizer's

    return (optax.apply_updates(log_gains, updates), opt_state, loss, global_norm(grad),
            jnp.sum(diverged), jnp.where(usable, costs, jnp.nan))  # fmt: skip


_ADAM_STATIC = ("ref_fns", "configs", "weights", "cvar", "opt")
#: The adam step compiled, as a run needs it, and as a smoke run does (LLVM -O1, which
#: compiles a second faster and runs 8 % slower: :func:`quadjax._base.compiling.quick_compile_pays`).
_adam_step = jit(_adam_update, static_argnames=_ADAM_STATIC)
_adam_step_quick = jit(_adam_update, options=quick_compile_options, static_argnames=_ADAM_STATIC)


@functools.lru_cache(maxsize=16)
def _optimizer(lr: float) -> optax.GradientTransformation:
    """The optax chain of :func:`adam`, one object per learning rate: ``_adam_step`` takes it
    as a static argument, which jax compares by identity, so another run at the same rate
    reuses the traced step instead of tracing the gradient again (3-4 s). optax loads here,
    at the first tuning run, and not with the package (0.07-0.1 s of every command's start)."""
    import optax

    return optax.chain(optax.zero_nans(), optax.clip_by_global_norm(1.0), optax.adam(lr))


def adam(lr: float = 0.05, quick: bool = False) -> Method:
    """One optax adam step per tuning step (clipped at global norm 1, NaNs zeroed).
    ``quick``: the step compiled for a short run (:data:`_adam_step_quick`)."""
    opt = _optimizer(float(lr))
    adam_step = _adam_step_quick if quick else _adam_step

    def init(x0, key=None):
        return (x0, opt.init(x0))

    def step(state, key, problem: Problem):
        lg, os = _replicated(state, problem.legs)  # the same placement every step
        lg, os, loss, gnorm, n_div, costs = adam_step(
            lg, os, problem.legs, problem.bound, opt=opt, **problem.static
        )
        return (lg, os), StepInfo(float(loss), float(gnorm), int(n_div), np.asarray(costs))

    def prepare(state, problem: Problem):
        # the step's own arguments: jax keeps the trace, the lowering and the executable
        # for its call
        lg, os = _replicated(state, problem.legs)
        return adam_step.lower(
            lg, os, problem.legs, problem.bound, opt=opt, **problem.static
        ).compile

    return Method("adam", init, step, lambda state: state[0], prepare)


@jit(static_argnames=("ref_fns", "configs", "weights", "cvar"))
def _fitness(population, legs, bound, *, ref_fns, configs, weights, cvar):
    """Fitness (P,) of a population of log-gains (leaves (P, 6)): candidate c flies every
    draw of every leg (columns c D_j .. c D_j + D_j - 1). Its loss over them (mean or CVaR
    of the healthy flights), plus the ordering penalty and ``DIVERGED_COST`` per diverged
    flight. Also returns the number of diverged flights."""
    n_pop = jax.tree_util.tree_leaves(population)[0].shape[0]
    costs, diverged = [], []  # (P, D_j) per leg: candidate c's flights in row c
    for leg, ref_fn, config in zip(legs, ref_fns, configs, strict=True):
        d = leg.flights.batch_shape[0]
        tiled = jax.tree_util.tree_map(lambda x: jnp.tile(x, (1,) * (x.ndim - 1) + (n_pop,)),
                                       leg.flights)  # fmt: skip
        c, dv = flight_costs(
            {k: jnp.repeat(v.T, d, axis=1) for k, v in population.items()}, leg.params, tiled,
            ref_fn=ref_fn, config=config, weights=weights,
        )  # fmt: skip
        costs.append(c.reshape(n_pop, d))
        diverged.append(dv.reshape(n_pop, d))
    c, dv = jnp.concatenate(costs, axis=1), jnp.concatenate(diverged, axis=1)
    usable = ~dv & jnp.isfinite(c)
    w = aggregate_weights(c, usable, cvar)
    loss = jnp.sum(w * jnp.where(usable, c, 0.0), axis=1)
    base = legs[0].params.gains
    pen = jax.vmap(lambda lg: order_penalty(with_log_gains(base, lg), bound))(population)
    return loss + pen + DIVERGED_COST * jnp.sum(dv, axis=1), jnp.sum(dv)


def cmaes(template: dict, population: int, sigma: float = 0.3) -> Method:
    """One generation of evosax's CMA-ES per step, on log-gains shaped like ``template``
    (needs the ``cmaes`` extra)."""
    try:
        from evosax.algorithms import CMA_ES
    except ImportError:  # pragma: no cover - depends on the install
        raise ValidationError(
            "method = 'cmaes' needs evosax: pip install 'quadjax[cmaes]'", "method"
        ) from None
    es = CMA_ES(population_size=population, solution=template)
    es_params = es.default_params.replace(std_init=sigma)
    ask, tell = jit(es.ask), jit(es.tell)

    def init(x0, key):
        return es.init(key, x0, es_params)

    def step(state, key, problem: Problem):
        k_ask, k_tell = jax.random.split(key)
        pop, state = ask(k_ask, state, es_params)
        fit, n_div = _fitness(pop, problem.legs, problem.bound, **problem.static)
        state, _ = tell(k_tell, pop, fit, state, es_params)
        return state, StepInfo(float(jnp.mean(fit)), None, int(n_div), None)

    return Method("cmaes", init, step, es.get_mean)


def random_search(population: int, sigma: float = 0.3) -> Method:
    """``population`` log-gain candidates drawn around the start per step; keeps the best."""

    def init(x0, key=None):
        return (x0, x0, jnp.asarray(jnp.inf, jnp.result_type(float)))  # start, best, its fit

    def step(state, key, problem: Problem):
        start, best, best_fit = state
        pop = {
            k: v[None] + sigma * jax.random.normal(jax.random.fold_in(key, i),
                                                   (population,) + v.shape, v.dtype)
            for i, (k, v) in enumerate(start.items())
        }  # fmt: skip
        fit, n_div = _fitness(pop, problem.legs, problem.bound, **problem.static)
        j = int(jnp.argmin(fit))
        if fit[j] < best_fit:
            best, best_fit = {k: v[j] for k, v in pop.items()}, fit[j]
        return (start, best, best_fit), StepInfo(float(jnp.mean(fit)), None, int(n_div), None)

    return Method("random", init, step, lambda state: state[1])
