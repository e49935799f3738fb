r"""Gain tuning through whole flights: gradients (optax adam), CMA-ES (evosax) or random
search, at an equal budget of flights per step.

The tuned gains (by default the controller's ``tunable`` ones: the AFBC's ``c1, c2,
gamma``, each an array of 6) are kept positive by a log parametrisation, :math:`g =
e^{\lambda}`. Each step draws a fresh set of gust seeds and inertia factors (uniform in
:math:`[1 - F, 1 + F]`) from every scenario of the tuning set (``--scenario 2,3`` tunes on
their mixture) and minimises

.. math::
    L = \mathrm{agg}_i\, J_i + P_{order},\qquad
    J_i = \int_{t_w}^{T} \lVert e_{pos}\rVert^2 + e_\psi^2\,dt
          + w_u \int_0^T \textstyle\sum_j (F_j - mg/4)^2\,dt + w_E\,E
          + w_\theta \int_0^T \phi^2 + \theta^2\,dt,

with agg the mean, or CVaR: the mean of the worst ``cvar`` fraction; :math:`t_w` the
metrics window start (``SimConfig.t_transient``, at most half the flight), :math:`E` the
rotor energy [J]. Defaults: ``w_effort = 1e-3`` [1/(N^2 s)] and ``w_energy = 1e-3`` [1/J] (an
energy rise of 10 J costs as much as 0.01 m^2 s of tracking), ``w_tilt = 0.3``
[1/(rad^2 s)] (a robustness margin: flights that start to rock in roll and pitch cost more
before they flip).

**Ordering** (:func:`order_ratios`, :math:`P_{order}`). The observer must stay faster than
the loop it feeds. Per channel, the observer's error poles are the roots of :math:`s^2 + k_1
s + k_2`, and the loop's those of the backstepping error system :math:`\dot z_1 = -c_1 z_1
+ z_2,\ \dot z_2 = -z_1 - c_2 z_2` (:math:`s^2 + (c_1 + c_2)s + c_1c_2 + 1`; PID: :math:`s^2
+ k_d s + k_p`). The ratio r = (observer's slowest pole rate) / (loop's slowest pole rate)
must stay at or above :math:`r_{min} = \min(1, r_{start})`. Resolution: the paper's own x
channel starts at r = 0.77 (observer 4 rad/s, loop 5.2 rad/s), so the bound is the starting
ratio where the start already breaks the order, 1 elsewhere. The tuning may never make a
channel's observer slower relative to its loop than the starting gains had it. It is a
penalty :math:`P_{order} = w_o \sum_i \max(0, r_{min,i} - r_i)^2` with :math:`w_o = 100`
(a ratio 0.1 below the bound costs 1, more than the whole cost J of a 10 s flight at the
paper's gains, about 0.6), and a validated point whose ratio falls more than
``ORDER_SLACK = 0.02`` below the bound is never returned as best.
The geometric controller has no such pair, so it has no penalty.

**Methods** (``TuneSpec.method``), each simulating ``batch`` flights per step:

- ``adam``: one gradient step on the ``batch`` flights' loss. Gradients are per flight: the
  log-gains are copied to every flight (6, B), so column i of the gradient of sum J_i is
  flight i's own. Diverged flights are left out by selection, not multiplication. The
  rollout is differentiated with the smooth rotor saturation and ``jax.checkpoint`` around
  every block of 100 steps. Adam with global-norm clipping at 1 and NaN gradients zeroed,
  ``lr = 0.05`` on the log-gains (about 5 % per step).
- ``cmaes``: one generation of evosax's CMA-ES on the log-gains (initial step ``sigma =
  0.3``, about 35 %). ``population`` candidates (default ``batch // 2``) each fly the same
  ``batch // population`` draws (common random numbers). With one draw per candidate, the
  ranking would mostly rank the draws: at the paper gains the draw-to-draw spread of a 10 s
  flight's cost is as large as the gain effects that matter. With every candidate on the
  same draws, a generation ranks the gains. Eight candidates on two draws keep the
  population near CMA-ES's default :math:`4 + 3\ln n`. The current gains are the
  distribution's mean.
- ``random``: the same candidates-by-draws split, with log-gains drawn around the starting
  point (normal, ``sigma`` in the log); the current gains are the best seen.

A candidate's fitness is its loss over its draws (mean or CVaR) plus :math:`P_{order}`, and
10 for each diverged flight.

A fixed validation set (seeds from a stream training never draws from) is evaluated every
``val_every`` steps with the sweep machinery (hard saturation, as a sweep runs), at the
scenario's own length (60 s for scenario 2; ``val_duration`` overrides it), even when
training flies shorter flights: a CMA-ES result once passed a 10 s validation and lost 127
of 1000 flights of 60 s. The gains
with the best validation score are returned. With ``checkpoint``, the state of the method,
the history and the best point are saved after every step, and ``resume`` continues from
them to the same result as an uninterrupted run (every step's draws and candidates are a
function of the base seed and the step alone).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from quadjax import files, layout
from quadjax.checks import gains_to_dict
from quadjax.controllers import get_controller
from quadjax.params import SUBSYSTEMS, Saturation, as_arrays
from quadjax.progress import Progress
from quadjax.sampling import (
    TRAIN_STREAM,
    VALIDATION_STREAM,
    perturb,
    sample_factors,
    stream_seed,
    trajectory_keys,
)
from quadjax.scenarios import Scenario, get_scenario
from quadjax.simulate import rollout
from quadjax.sweep import COLUMNS, SweepSpec, position_rms, run_sweep
from quadjax.validation import ValidationError, check_count, check_range, check_seed, fail

METHODS = ("adam", "cmaes", "random")
ORDER_WEIGHT = 100.0  # w_o of the ordering penalty
ORDER_SLACK = 0.02  # a validated point more than this below the ordering bound is not returned
DIVERGED_COST = 10.0  # added to a candidate's fitness per diverged flight (cmaes, random)
CHECKPOINT = "checkpoint.npz"


class LossWeights(NamedTuple):
    effort: float = 1e-3  # [1/(N^2 s)]
    energy: float = 1e-3  # [1/J]
    tilt: float = 0.3  # [1/(rad^2 s)]


@dataclasses.dataclass
class TuneResult:
    gains: NamedTuple  # best gains by validation (the controller's gains pytree)
    names: tuple  # the gains tuned
    history: list  # one dict per optimisation step
    best_step: int
    compile_s: float
    step_s: float  # mean seconds per optimisation step after the first
    method: str = "adam"
    scenarios: tuple = ()  # the scenario numbers tuned on
    order: dict | None = None  # ordering ratios and bounds of the returned gains


def _with_log_gains(gains, log_gains):
    """``gains`` with the tuned ones set from their logarithms."""
    return gains._replace(**{k: jnp.exp(v) for k, v in log_gains.items()})


def flight_costs(log_gains: dict, params, gust_keys, factors, *, ref_fn, config, weights):
    """The costs J_i (B,) and divergence flags (B,) of the batch of flights with gust keys
    ``gust_keys`` (B,) and perturbation ``factors`` (B, 4), differentiable in ``log_gains``
    (the tuned gains' logarithms, shared ``(6,)`` or per flight ``(6, B)``; the others stay
    ``params.gains``). One batch-last rollout (:mod:`quadjax.layout`)."""
    p = perturb(params._replace(gains=_with_log_gains(params.gains, log_gains)), factors.T)
    _, _, m = rollout(p, gust_keys, ref_fn, config, remat=True)
    cost = (
        m.tracking_cost
        + weights.effort * m.effort
        + weights.energy * m.energy_j
        + weights.tilt * m.tilt_cost
    )
    return cost, m.diverged


def _norm(tree):
    return jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(tree)))


def aggregate_weights(costs, usable, cvar: float | None):
    """Weights (..., n) that turn per-trajectory costs (..., n) into the loss: the mean over
    the usable trajectories, or CVaR: the mean of the worst ``cvar`` fraction of them."""
    n = costs.shape[-1]
    w = usable.astype(costs.dtype)
    if cvar is not None:
        k = max(1, int(np.ceil(cvar * n)))
        ranked = jnp.where(usable, costs, -jnp.inf)
        threshold = jax.lax.top_k(ranked, k)[0][..., -1:]
        w = w * (ranked >= threshold)
    return w / jnp.maximum(w.sum(axis=-1, keepdims=True), 1.0)


# ---------------------------------------------------------------- ordering of the poles


def _slowest_rate(a1, a0):
    """The slowest decay rate of the roots of s^2 + a1 s + a0 (a1, a0 > 0): (a1 - sqrt(a1^2 -
    4 a0)) / 2 for real roots, a1 / 2 for complex ones; the square root's gradient is kept
    finite on both sides (double where)."""
    disc = a1**2 - 4.0 * a0
    real = disc > 0
    root = jnp.sqrt(jnp.where(real, disc, 1.0))
    return jnp.where(real, 0.5 * (a1 - root), 0.5 * a1)


def _loop_polynomial(gains):
    """(a1, a0) of the loop's error polynomial per channel, or None (see the docstring)."""
    fields = type(gains)._fields
    if "c1" in fields and "c2" in fields:
        return gains.c1 + gains.c2, gains.c1 * gains.c2 + 1.0
    if "kp" in fields and "kd" in fields:
        return gains.kd, gains.kp
    return None


def order_ratios(gains):
    """Per channel (6,): the observer's slowest pole rate over the loop's, or None where the
    controller has no loop polynomial (the geometric controller)."""
    loop = _loop_polynomial(gains)
    if loop is None or "k1" not in type(gains)._fields:
        return None
    return _slowest_rate(gains.k1, gains.k2) / _slowest_rate(*loop)


def order_penalty(gains, bound):
    """P_order = w_o sum_i max(0, bound_i - r_i)^2 (zero without a loop polynomial)."""
    r = order_ratios(gains)
    if r is None:
        return jnp.zeros(())
    return ORDER_WEIGHT * jnp.sum(jnp.maximum(bound - r, 0.0) ** 2, axis=0)


# ---------------------------------------------------------------- one step of each method


class Leg(NamedTuple):
    """One scenario of the tuning set, as a step flies it (static parts apart)."""

    params: object  # the scenario's params (arrays)
    keys: jax.Array  # (B_j,) gust keys of the step's draws
    factors: jax.Array  # (B_j, 4) their perturbation factors


def _costs(per_flight, legs, *, ref_fns, configs, weights):
    """Costs and divergence flags of every leg's flights, concatenated; ``per_flight`` is one
    dict of (6, B_j) log-gains per leg."""
    out = [
        flight_costs(lg, leg.params, leg.keys, leg.factors, ref_fn=r, config=c, weights=weights)
        for lg, leg, r, c in zip(per_flight, legs, ref_fns, configs, strict=True)
    ]
    return jnp.concatenate([o[0] for o in out]), jnp.concatenate([o[1] for o in out])


@functools.partial(jax.jit, static_argnames=("ref_fns", "configs", "weights", "cvar", "opt"))
def _train_step(log_gains, opt_state, legs, bound, *, ref_fns, configs, weights, cvar, opt):
    """One adam step on every leg's flights. A trajectory that diverged (or whose gradient
    is not finite) is left out by selection, not by multiplication, so its NaN cannot leak
    into the others."""
    per_flight = [
        {k: layout.broadcast(v, leg.keys.shape) for k, v in log_gains.items()} for leg in legs
    ]

    def total(pf):
        costs, diverged = _costs(pf, legs, ref_fns=ref_fns, configs=configs, weights=weights)
        return jnp.sum(costs), (costs, diverged)

    grads, (costs, diverged) = jax.grad(total, has_aux=True)(per_flight)
    grads = jax.tree_util.tree_map(lambda *g: jnp.concatenate(g, axis=-1), *grads)  # (6, B)
    finite = jnp.stack(
        [jnp.all(jnp.isfinite(g), axis=0) for g in jax.tree_util.tree_leaves(grads)]
    ).all(axis=0)
    usable = ~diverged & finite & jnp.isfinite(costs)
    w = aggregate_weights(costs, usable, cvar)
    grad = jax.tree_util.tree_map(lambda g: jnp.sum(w * jnp.where(usable, g, 0.0), axis=-1), grads)
    base = legs[0].params.gains
    pen, pen_grad = jax.value_and_grad(lambda lg: order_penalty(_with_log_gains(base, lg), bound))(
        log_gains
    )
    grad = jax.tree_util.tree_map(jnp.add, grad, pen_grad)
    loss = jnp.sum(w * jnp.where(usable, costs, 0.0)) + pen
    updates, opt_state = opt.update(grad, opt_state, log_gains)
    return (optax.apply_updates(log_gains, updates), opt_state, loss, _norm(grad),
            jnp.sum(diverged))  # fmt: skip


@functools.partial(jax.jit, static_argnames=("ref_fns", "configs", "weights", "cvar"))
def _fitness(population, legs, bound, *, ref_fns, configs, weights, cvar):
    """Fitness (P,) of a population of log-gains (leaves (P, 6)): candidate c flies every
    draw of every leg (columns c D_j .. c D_j + D_j - 1). Its loss over them (mean or CVaR
    of the healthy flights), plus the ordering penalty and ``DIVERGED_COST`` per diverged
    flight. Also returns the number of diverged flights."""
    n_pop = jax.tree_util.tree_leaves(population)[0].shape[0]
    costs, diverged = [], []  # (P, D_j) per leg: candidate c's flights in row c
    for leg, ref_fn, config in zip(legs, ref_fns, configs, strict=True):
        d = leg.keys.shape[0]
        c, dv = flight_costs(
            {k: jnp.repeat(v.T, d, axis=1) for k, v in population.items()}, leg.params,
            jnp.tile(leg.keys, n_pop), jnp.tile(leg.factors, (n_pop, 1)), ref_fn=ref_fn,
            config=config, weights=weights,
        )  # fmt: skip
        costs.append(c.reshape(n_pop, d))
        diverged.append(dv.reshape(n_pop, d))
    c, dv = jnp.concatenate(costs, axis=1), jnp.concatenate(diverged, axis=1)
    usable = ~dv & jnp.isfinite(c)
    w = aggregate_weights(c, usable, cvar)
    loss = jnp.sum(w * jnp.where(usable, c, 0.0), axis=1)
    base = legs[0].params.gains
    pen = jax.vmap(lambda lg: order_penalty(_with_log_gains(base, lg), bound))(population)
    return loss + pen + DIVERGED_COST * jnp.sum(dv, axis=1), jnp.sum(dv)


class _Method:
    """One tuning method: its state, one step, and the gains it currently proposes."""

    def __init__(self, spec, names, log_gains0):
        self.spec, self.names, self.start = spec, names, log_gains0
        if spec.method == "adam":
            self.opt = optax.chain(
                optax.zero_nans(), optax.clip_by_global_norm(1.0), optax.adam(spec.lr)
            )
            self.state = (log_gains0, self.opt.init(log_gains0))
        elif spec.method == "cmaes":
            try:
                from evosax.algorithms import CMA_ES
            except ImportError:  # pragma: no cover - depends on the install
                raise ValidationError(
                    "method = 'cmaes' needs evosax: pip install 'quadjax[cmaes]'", "method"
                ) from None
            self.es = CMA_ES(population_size=spec.population_size, solution=log_gains0)
            self.es_params = self.es.default_params.replace(std_init=spec.sigma)
            self.ask, self.tell = jax.jit(self.es.ask), jax.jit(self.es.tell)
            self.state = self.es.init(jax.random.key(spec.base_seed), log_gains0, self.es_params)
        else:
            self.state = (log_gains0, jnp.asarray(jnp.inf, jnp.result_type(float)))

    def current(self):
        """The log-gains proposed now: adam's iterate, CMA-ES's mean, random search's best."""
        return self.es.get_mean(self.state) if self.spec.method == "cmaes" else self.state[0]

    def step(self, step, legs, bound, static):
        """Advance one step; returns (train loss, gradient norm or None, diverged flights)."""
        spec = self.spec
        key = jax.random.fold_in(jax.random.key(spec.base_seed), step)
        if spec.method == "adam":
            lg, os = self.state
            lg, os, loss, gnorm, n_div = _train_step(lg, os, legs, bound, opt=self.opt, **static)
            self.state = (lg, os)
            return float(loss), float(gnorm), int(n_div)
        if spec.method == "cmaes":
            k_ask, k_tell = jax.random.split(key)
            pop, state = self.ask(k_ask, self.state, self.es_params)
            fit, n_div = _fitness(pop, legs, bound, **static)
            self.state, _ = self.tell(k_tell, pop, fit, state, self.es_params)
            return float(jnp.mean(fit)), None, int(n_div)
        pop = {
            k: v[None] + spec.sigma * jax.random.normal(jax.random.fold_in(key, i),
                                                        (spec.population_size,) + v.shape, v.dtype)
            for i, (k, v) in enumerate(self.start.items())
        }  # fmt: skip
        fit, n_div = _fitness(pop, legs, bound, **static)
        best = int(jnp.argmin(fit))
        if fit[best] < self.state[1]:
            self.state = ({k: v[best] for k, v in pop.items()}, fit[best])
        return float(jnp.mean(fit)), None, int(n_div)


# ---------------------------------------------------------------- validation, records


def validation_score(table_summary: dict, energy_ref: float | None) -> float:
    """Mean position rms (sqrt(rms_x^2 + rms_y^2 + rms_z^2) averaged over the healthy flights
    of the set) plus 10 times the diverged fraction (one lost flight in 32 costs 0.31 m) and
    10 per unit of mean-energy rise beyond 10 % of the paper gains'."""
    rows, _ = table_summary
    col = {c: i for i, c in enumerate(COLUMNS)}
    ok = rows[:, col["diverged"]] < 0.5
    pos = position_rms(rows[ok])
    score = float(pos.mean()) if ok.any() else 1e3
    score += 10.0 * float((~ok).mean())
    if energy_ref and ok.any():
        score += 10.0 * max(0.0, float(rows[ok][:, col["energy_j"]].mean()) / energy_ref - 1.10)
    return score


def _row(step, loss, val, gnorm, gains, names) -> dict:
    row = {"step": step, "train_loss": loss, "val_loss": val, "grad_norm": gnorm}
    for n in names:
        values = np.asarray(getattr(gains, n)).reshape(-1)
        labels = SUBSYSTEMS if len(values) == 6 else range(len(values))
        for sub, v in zip(labels, values, strict=True):
            row[f"{n}_{sub}"] = float(v)
    return row


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """What a tuning run does (validated on construction)."""

    steps: int = 30  # optimisation steps
    batch: int = 16  # flights simulated per step (all methods)
    base_seed: int = 0
    names: tuple | None = None  # the gains tuned (default: the controller's tunable ones)
    lr: float = 0.05  # adam learning rate on the log-gains
    inertia_spread: float = 0.4
    cvar: float | None = None  # minimise the mean of the worst fraction instead of the mean
    val_every: int = 5
    val_count: int = 64  # validation flights per scenario
    val_duration: float | None = None  # validation flight length [s] (default: see tune)
    weights: LossWeights = LossWeights()
    method: str = "adam"  # adam, cmaes or random
    population: int | None = None  # cmaes / random candidates per step (default batch // 2)
    sigma: float = 0.3  # cmaes initial step / random search spread, in the log-gains

    def __post_init__(self):
        for name in ("steps", "batch", "val_every", "val_count"):
            object.__setattr__(self, name, check_count(name, getattr(self, name)))
        object.__setattr__(self, "base_seed", check_seed(self.base_seed))
        object.__setattr__(self, "lr", check_range("lr", self.lr, 0.0, 10.0, lo_open=True))
        object.__setattr__(self, "inertia_spread",
                           check_range("inertia_spread", self.inertia_spread, 0.0, 1.0))  # fmt: skip
        object.__setattr__(self, "sigma", check_range("sigma", self.sigma, 0.0, 3.0, lo_open=True))
        if self.cvar is not None:
            object.__setattr__(self, "cvar", check_range("cvar", self.cvar, 0.0, 1.0,
                                                         lo_open=True, hi_open=False))  # fmt: skip
        if self.method not in METHODS:
            fail("method", self.method, f"one of {', '.join(METHODS)}")
        if self.val_duration is not None:
            object.__setattr__(self, "val_duration", check_range(
                "val_duration", self.val_duration, 0.0, 1e5, lo_open=True))  # fmt: skip
        if self.population is not None:
            object.__setattr__(self, "population", check_count("population", self.population))
        if self.method != "adam":
            if self.population_size < 2 or self.batch % self.population_size:
                fail("population", self.population_size,
                     f"an integer >= 2 that divides batch = {self.batch} (each candidate flies "
                     "batch / population draws)")  # fmt: skip
        if self.names is not None:
            names = (self.names,) if isinstance(self.names, str) else tuple(self.names)
            if not names:
                fail("names", self.names, "at least one gain name")
            object.__setattr__(self, "names", names)

    @property
    def population_size(self) -> int:
        return self.population or max(2, self.batch // 2)

    @property
    def draws_per_step(self) -> int:
        """Flights of distinct draws per step: the batch (adam), or the draws that every
        candidate flies (cmaes, random)."""
        return self.batch if self.method == "adam" else self.batch // self.population_size


def _split(total: int, parts: int) -> list:
    """``total`` as ``parts`` near-equal counts (the first ones larger), each at least 1."""
    return [max(1, total // parts + (i < total % parts)) for i in range(parts)]


def _fingerprint(spec, scenarios, names) -> str:
    """What a checkpoint must match to be resumed."""
    d = {"spec": repr(spec), "names": list(names),
         "scenarios": [(sc.number, repr(sc.config), repr(jax.tree_util.tree_map(
             lambda x: np.asarray(x).tolist(), sc.params)))
             for sc in scenarios]}  # fmt: skip
    return json.dumps(d, sort_keys=True)


def _owner(fingerprint: str) -> str:
    return hashlib.sha256(fingerprint.encode()).hexdigest()[:16]


def _save_checkpoint(path: Path, method, meta: dict):
    leaves = jax.tree_util.tree_leaves(method.state)
    arrays = {f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)}
    files.write_checked_npz(path, _owner(meta["fingerprint"]), meta=np.asarray(json.dumps(meta)),
                            **arrays)  # fmt: skip


def _load_checkpoint(path: Path, method, fingerprint: str) -> dict:
    if not path.exists():
        raise ValidationError(f"resume: no checkpoint {path} (was the run started with this "
                              "out folder?)", "resume")  # fmt: skip
    try:
        z = files.read_checked_npz(path, _owner(fingerprint))
    except files.DamagedFile as e:
        if e.reason.startswith("belongs to another spec"):
            raise ValidationError(
                f"resume: the checkpoint {path} belongs to another run (scenario, gains, method "
                "or settings differ); give the same command as the interrupted run",
                "resume",
            ) from None
        raise ValidationError(f"resume: the checkpoint {path} is damaged ({e.reason}); start "
                              "over: the same command without --resume, with --force",
                              "resume") from None  # fmt: skip
    meta = json.loads(str(z["meta"]))
    treedef = jax.tree_util.tree_structure(method.state)
    old = jax.tree_util.tree_leaves(method.state)
    if len(z) - 1 != len(old):
        raise ValidationError(f"resume: the checkpoint {path} holds another method's state; "
                              "give the same command as the interrupted run", "resume")  # fmt: skip
    leaves = [jnp.asarray(z[f"leaf{i}"], o.dtype) for i, o in enumerate(old)]
    method.state = jax.tree_util.tree_unflatten(treedef, leaves)
    return meta


def tune(
    scenarios: Scenario | Sequence[Scenario],
    spec: TuneSpec = TuneSpec(),
    *,
    progress: bool = False,
    checkpoint: Path | str | None = None,
    resume: bool = False,
    on_step: Callable[[int], None] | None = None,
) -> TuneResult:
    """Tune ``spec.names`` of the controller's gains on ``scenarios`` (one, or a mixture
    whose every step draws from each; they share the controller and the gains); see the
    module docstring. With ``checkpoint`` (a file path) the run is saved after every step
    and ``resume`` continues it. ``on_step(step)`` runs after each step's checkpoint."""
    if not isinstance(spec, TuneSpec):
        fail("spec", spec, "a quadjax.tune.TuneSpec")
    scs = (scenarios,) if isinstance(scenarios, Scenario) else tuple(scenarios)
    if not scs or not all(isinstance(s, Scenario) for s in scs):
        fail("scenarios", scenarios, "a Scenario or a list of them")
    sc = scs[0]
    if any(s.config.controller != sc.config.controller for s in scs):
        fail("scenarios", [s.config.controller for s in scs], "scenarios with one controller")
    controller = get_controller(sc.config.controller)
    names = spec.names or controller.tunable
    for n in names:
        if n not in controller.gains._fields:
            fail("names", n, f"gain names of the {controller.name} controller among "
                 f"{', '.join(controller.gains._fields)}")  # fmt: skip
    if resume and checkpoint is None:
        fail("resume", resume, "a checkpoint path to resume from")

    user_gains = sc.params.gains
    legs_params = [as_arrays(s.params._replace(gains=user_gains)) for s in scs]
    static = {
        "ref_fns": tuple(s.ref_fn for s in scs),
        "configs": tuple(s.config.replace(record_every=0, saturation=Saturation.SMOOTH)
                         for s in scs),  # fmt: skip
        "weights": spec.weights, "cvar": spec.cvar,
    }  # fmt: skip
    log_gains0 = {n: jnp.log(getattr(legs_params[0].gains, n)) for n in names}
    method = _Method(spec, names, log_gains0)
    r0 = order_ratios(as_arrays(user_gains))
    bound = jnp.minimum(1.0, r0) if r0 is not None else jnp.ones(6)
    dtype = jnp.result_type(float)
    draws = _split(spec.draws_per_step, len(scs))
    train_seeds = [stream_seed(spec.base_seed, TRAIN_STREAM + j) for j in range(len(scs))]
    val_seeds = [stream_seed(spec.base_seed, VALIDATION_STREAM + j) for j in range(len(scs))]

    def current_gains(lg):
        # untuned gains keep the user's values exactly (not their float32 round trip)
        exact = {
            k: np.asarray(getattr(user_gains, k), np.float64) for k in controller.gains._fields
        }
        tuned = {k: np.exp(np.asarray(v, np.float64)) for k, v in lg.items()}
        return controller.gains(**{**exact, **tuned})

    def order_ok(gains) -> bool:
        r = order_ratios(as_arrays(gains))
        return r is None or bool(jnp.all(r >= bound - ORDER_SLACK))

    # validation flies the scenario's own length (at least the training flights'): a gain set
    # can pass 10 s and diverge within 60 s (the tuning report found one)
    val_scs = [
        s.replace(config=s.config.replace(duration=spec.val_duration or max(
            s.config.duration, get_scenario(s.number).config.duration)))
        for s in scs
    ]  # fmt: skip

    def validate(gains) -> list:
        out = []
        for s, seed in zip(val_scs, val_seeds, strict=True):
            val = SweepSpec(spec.val_count, spec.inertia_spread, base_seed=seed)
            r = run_sweep(s.replace(params=s.params._replace(gains=gains)), val,
                          chunk=spec.val_count)  # fmt: skip
            out.append((r.table, r.summary))
        return out

    def score(vals, energy_refs) -> float:
        return float(np.mean([validation_score(v, e) for v, e in zip(vals, energy_refs,
                                                                      strict=True)]))  # fmt: skip

    fingerprint = _fingerprint(spec, scs, names)
    path = None if checkpoint is None else Path(checkpoint)
    if resume:
        meta = _load_checkpoint(path, method, fingerprint)
        energy_refs, history = meta["energy_refs"], meta["history"]
        best_gains = controller.gains(**{k: np.asarray(v, np.float64)
                                         for k, v in meta["best"][2].items()})  # fmt: skip
        best = (meta["best"][0], meta["best"][1], best_gains)
        compile_s, t_steps, wall0 = meta["compile_s"], meta["t_steps"], meta["wall_s"]
        first = meta["step"] + 1
    else:
        start_vals = validate(current_gains(log_gains0))
        energy_refs = [
            (float(v[1]["metrics"]["energy_j"]["mean"]) if v[1]["metrics"]["energy_j"] else None)
            for v in start_vals
        ]
        best = (score(start_vals, energy_refs), 0, current_gains(log_gains0))
        history = [_row(0, None, best[0], None, best[2], names)]
        history[0].update(train_diverged=None, flights=0, step_s=None, wall_s=0.0)
        compile_s, t_steps, wall0, first = 0.0, [], 0.0, 1
    bar = Progress(spec.steps, progress, unit="step")
    bar.update(first - 1)
    t_run = time.perf_counter()
    for step in range(first, spec.steps + 1):
        legs = []
        for j, (d, seed) in enumerate(zip(draws, train_seeds, strict=True)):
            idx = np.arange((step - 1) * d, step * d)
            gk, _ = trajectory_keys(seed, idx)
            fac = jnp.asarray(sample_factors(seed, idx, spec.inertia_spread), dtype)
            legs.append(Leg(legs_params[j], gk, fac))
        t0 = time.perf_counter()
        loss, gnorm, n_div = method.step(step, legs, bound, static)
        dt_step = time.perf_counter() - t0
        if step == 1:
            compile_s = dt_step
        else:
            t_steps.append(dt_step)
        gains = current_gains(method.current())
        val = None
        if step % spec.val_every == 0 or step == spec.steps:
            val = score(validate(gains), energy_refs)
            if val < best[0] and order_ok(gains):
                best = (val, step, gains)
        row = _row(step, loss, val, gnorm, gains, names)
        row.update(train_diverged=n_div, flights=step * spec.batch, step_s=dt_step,
                   wall_s=wall0 + time.perf_counter() - t_run)  # fmt: skip
        history.append(row)
        if path is not None:
            _save_checkpoint(path, method, {
                "fingerprint": fingerprint, "step": step, "history": history,
                "best": [best[0], best[1], gains_to_dict(best[2])],
                "energy_refs": energy_refs, "compile_s": compile_s, "t_steps": t_steps,
                "wall_s": row["wall_s"],
            })  # fmt: skip
        text = f", val {val:.4f}" if val is not None else ""
        bar.update(1, text=f": train loss {loss:.4f}{text}" +
                   (f", |grad| {gnorm:.3g}" if gnorm is not None else ""))  # fmt: skip
        if on_step is not None:
            on_step(step)
    bar.close()
    r = order_ratios(as_arrays(best[2]))
    order = None if r is None else {
        "ratio": np.asarray(r, np.float64).tolist(), "bound": np.asarray(bound).tolist()
    }  # fmt: skip
    return TuneResult(
        best[2], names, history, best[1], compile_s,
        float(np.mean(t_steps)) if t_steps else float("nan"), spec.method,
        tuple(s.number for s in scs), order,
    )  # fmt: skip
