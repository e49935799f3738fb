"""The tuning driver: :class:`TuneSpec`, :func:`tune` and its typed :class:`TuneResult`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base.compiling import Background, Beside, quick_compile_pays
from quadjax._base.progress import Progress
from quadjax._base.validation import (
    Spec,
    check_count,
    check_range,
    fail,
    inertia_spread_field,
    seed_field,
    spec_field,
)
from quadjax.analysis.sampling import TRAIN_STREAM, draw_disturbance, spreads, stream_seed
from quadjax.analysis.tuning import checkpoint as ckpt
from quadjax.analysis.tuning import methods
from quadjax.analysis.tuning.adversarial import Adversary, concat, harden, worst_starts
from quadjax.analysis.tuning.loss import LossWeights, training_config, with_log_gains
from quadjax.analysis.tuning.ordering import order_bound, order_ok, order_ratios
from quadjax.analysis.tuning.validation import TAIL_COUNT, Validator, energy_refs, mean_score
from quadjax.loop import disturbance as dist
from quadjax.loop.checks import check_gradient_duration
from quadjax.loop.scenarios import Scenario
from quadjax.models.controllers import get_controller
from quadjax.params import SUBSYSTEMS, as_arrays

METHODS = ("adam", "cmaes", "random")


@dataclasses.dataclass(frozen=True)
class TuneSpec(Spec):
    """What a tuning run does (validated on construction)."""

    steps: int = spec_field(30, "optimisation steps")
    batch: int = spec_field(
        16, "flights simulated per step (16: near the least wall time for the gradient's noise)"
    )
    base_seed: int = seed_field()
    names: tuple | None = spec_field(
        None,
        "comma-separated gain names (default: the controller's "
        "tunable ones, afbc: c1,c2,gamma,k1,k2)",
        flag="--tune",
        type=str,
    )
    lr: float = spec_field(0.05, "adam learning rate on the log-gains")
    inertia_spread: float = inertia_spread_field()
    cvar: float | None = spec_field(
        None, "minimise the mean of the worst fraction instead of the mean", type=float
    )
    val_every: int = spec_field(5, "validate every K steps")
    val_count: int = spec_field(64, "validation flights per scenario")
    val_duration: float | None = spec_field(
        None,
        "validation flight length [s] (default: the scenario's, at least the training flights'",
        type=float,
    )
    weights: LossWeights = LossWeights()
    method: str = spec_field(
        "adam",
        "adam (gradients), cmaes (evosax, the cmaes extra) or random search",
        choices=METHODS,
    )
    population: int | None = spec_field(
        None,
        "cmaes / random: candidates per step, each flying "
        "batch / population draws (default: batch / 2)",
        type=int,
    )
    sigma: float = spec_field(0.3, "cmaes initial step / random spread in the log-gains")
    adversary: Adversary | None = None  # adversarial training flights (adam only)
    tail_count: int = spec_field(
        0,
        "tail screen: a better point is returned only if it loses none "
        f"of N more held-out flights ({TAIL_COUNT} with --adversarial)",
    )

    def __post_init__(self):
        for name, most in (("steps", 100_000), ("batch", 65_536), ("val_every", 100_000),
                           ("val_count", 100_000)):  # fmt: skip
            self._check(name, check_count, most)
        self._seed("base_seed")
        self._check("lr", check_range, 0.0, 10.0, lo_open=True)
        self._check("inertia_spread", check_range, 0.0, 1.0)
        self._check("sigma", check_range, 0.0, 3.0, lo_open=True)
        if self.cvar is not None:
            self._check("cvar", check_range, 0.0, 1.0, lo_open=True, hi_open=False)
        if self.method not in METHODS:
            fail("method", self.method, f"one of {', '.join(METHODS)}")
        if self.val_duration is not None:
            self._check("val_duration", check_range, 0.0, 1e5, lo_open=True)
        if self.population is not None:
            self._check("population", check_count)
        if self.method != "adam":
            if self.population_size < 2 or self.batch % self.population_size:
                fail("population", self.population_size,
                     f"an integer >= 2 that divides batch = {self.batch} (each candidate flies "
                     "batch / population draws)")  # fmt: skip
        if self.adversary is not None:
            if not isinstance(self.adversary, Adversary):
                fail("adversary", self.adversary, "a quadjax.analysis.tuning.Adversary or None")
            if self.method != "adam":
                fail("adversarial", self.method, "method adam (the hardened flights need the "
                     "gradient's per-flight costs)")  # fmt: skip
        if self.tail_count != 0:  # 0: no tail screen
            if isinstance(self.tail_count, bool) or not isinstance(self.tail_count, int) or \
                    self.tail_count < 0:  # fmt: skip
                fail("tail_count", self.tail_count, "0 (no tail screen) or a positive integer")
        if self.adversary is not None and self.adversary.count > self.batch:
            fail("adversary.count", self.adversary.count, f"at most batch = {self.batch}")
        if self.names is not None:
            names = (self.names,) if isinstance(self.names, str) else tuple(self.names)
            if not names:
                fail("names", self.names, "at least one gain name")
            object.__setattr__(self, "names", names)  # a tuple, as the spec hashes it

    @property
    def population_size(self) -> int:
        return self.population or max(2, self.batch // 2)

    @property
    def draws_per_step(self) -> int:
        """Flights of distinct draws per step: the batch (adam), or the draws that every
        candidate flies (cmaes, random)."""
        return self.batch if self.method == "adam" else self.batch // self.population_size

    def make_method(self, template: dict, quick: bool = False) -> methods.Method:
        """The method's functions; ``quick``: adam's step compiled for a short run."""
        if self.method == "adam":
            return methods.adam(self.lr, quick)
        if self.method == "cmaes":
            return methods.cmaes(template, self.population_size, self.sigma)
        return methods.random_search(self.population_size, self.sigma)


@dataclasses.dataclass
class TuneResult:
    """A tuning run: the returned gains and how it got there."""

    gains: NamedTuple  # best gains by validation (the controller's gains pytree)
    names: tuple  # the gains tuned
    history: list  # one dict per optimisation step (see history_frame)
    best_step: int  # the step whose gains were returned (0: the start)
    compile_s: float  # the first step's seconds (its compilation included, unless traced_s)
    step_s: float  # mean seconds per optimisation step after the first
    method: str = "adam"
    scenarios: tuple = ()  # the scenario numbers tuned on
    order: dict | None = None  # ordering ratios and bounds of the returned gains
    flights: int = 0  # training flights simulated (hardened ones and the ascent's included)
    wall_s: float = 0.0
    val_flights: int = 0  # validation and tail-screen flights (at the validation length)
    best_score: float | None = None  # the returned gains' validation score
    quick_compile: bool = False  # the step compiled for a short run (compiling.quick_compile_pays)
    # the first step's tracing, lowering and compilation [s], done beside the starting
    # gains' validation (then not in compile_s); None where the first step did them itself
    traced_s: float | None = None

    @property
    def val_loss(self) -> np.ndarray:
        """(steps + 1,) validation score per step (NaN where not validated)."""
        return np.asarray([np.nan if r["val_loss"] is None else r["val_loss"]
                           for r in self.history])  # fmt: skip

    def to_pandas(self):
        """The history as a pandas DataFrame (needs pandas: the ``jupyter`` extra)."""
        try:
            import pandas as pd
        except ImportError:  # pragma: no cover - depends on the environment
            raise ImportError("TuneResult.to_pandas needs pandas: pip install "
                              "'quadjax[jupyter]' (or pip install pandas)") from None  # fmt: skip
        return pd.DataFrame(self.history)


class Best(NamedTuple):
    score: float
    step: int
    gains: NamedTuple


def _split(total: int, parts: int) -> list:
    """``total`` as ``parts`` near-equal counts (the first ones larger), each at least 1."""
    return [max(1, total // parts + (i < total % parts)) for i in range(parts)]


def _row(step, info, val, gains, names) -> dict:
    row = {"step": step, "train_loss": None if info is None else info.loss, "val_loss": val,
           "grad_norm": None if info is None else info.grad_norm}  # fmt: skip
    for n in names:
        values = np.asarray(getattr(gains, n)).reshape(-1)
        labels = SUBSYSTEMS if len(values) == 6 else range(len(values))
        for sub, v in zip(labels, values, strict=True):
            row[f"{n}_{sub}"] = float(v)
    return row


def _host(gains):
    """``gains`` in float64 NumPy arrays: the ordering's checks of a run's gains between its
    steps run on the host (:mod:`~quadjax.analysis.tuning.ordering`)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), gains)


def _gains_dict(gains) -> dict:
    return {k: np.asarray(v, np.float64).tolist() for k, v in gains._asdict().items()}


@dataclasses.dataclass
class RunState:
    """A tuning run between two steps: what the checkpoint saves, as it is."""

    step: int  # the last step done (0: the start, validated)
    method_state: Any  # the method's pytree (adam's moments, CMA-ES's distribution, ...)
    starts: list | None  # adversarial: the next step's starting flights, one batch a leg
    history: list  # one row per step
    best: Best
    refs: list  # the energy references of the validation score
    compile_s: float = 0.0
    t_steps: list = dataclasses.field(default_factory=list)
    wall_s: float = 0.0
    flights: int = 0
    val_flights: int = 0

    def meta(self, fingerprint: str) -> dict:
        """Everything but the arrays, for the checkpoint's JSON."""
        return {"fingerprint": fingerprint, "step": self.step, "history": self.history,
                "flights": self.flights, "val_flights": self.val_flights,
                "best": [self.best.score, self.best.step, _gains_dict(self.best.gains)],
                "energy_refs": self.refs, "compile_s": self.compile_s,
                "t_steps": self.t_steps, "wall_s": self.wall_s}  # fmt: skip


class TuningRun:
    """The fixed context of one tuning run (scenarios, method, validator, draws) and its
    three moves: :meth:`init` (validate the starting gains), :meth:`step` (one optimisation
    step, validated every ``val_every``) and :meth:`result`."""

    def __init__(self, scs: tuple, spec: TuneSpec):
        sc = scs[0]
        self.scs, self.spec = scs, spec
        self.controller = controller = get_controller(sc.config.controller)
        self.names = names = spec.names or controller.tunable
        self.user_gains = sc.params.gains
        self.legs_params = [as_arrays(s.params._replace(gains=self.user_gains)) for s in scs]
        self.configs = tuple(training_config(s.config) for s in scs)
        self.ref_fns = tuple(s.ref_fn for s in scs)
        self.log_gains0 = {n: jnp.log(getattr(self.legs_params[0].gains, n)) for n in names}
        self.draws = _split(spec.draws_per_step, len(scs))
        self.quick = spec.method == "adam" and short_run(spec, self.configs)
        self.method = spec.make_method(self.log_gains0, self.quick)
        self.bound = order_bound(_host(self.user_gains))
        self.train_seeds = [stream_seed(spec.base_seed, TRAIN_STREAM + j) for j in range(len(scs))]
        self.validator = Validator.of(scs, spec.base_seed, spec.val_count, spec.tail_count,
                                      spec.inertia_spread, spec.val_duration)  # fmt: skip
        self.spreads = jnp.asarray(spreads(spec.inertia_spread), jnp.result_type(float))
        self.fingerprint = ckpt.fingerprint(spec, scs, names)
        self.drawn, self.traced_s = {}, None

    def gains_of(self, log_gains):
        """The controller's gains at ``log_gains``: untuned gains keep the user's values
        exactly (not their float32 round trip)."""
        exact = {k: np.asarray(getattr(self.user_gains, k), np.float64)
                 for k in self.controller.gains._fields}  # fmt: skip
        tuned = {k: np.exp(np.asarray(v, np.float64)) for k, v in log_gains.items()}
        return self.controller.gains(**{**exact, **tuned})

    def step_draws(self, step: int) -> list:
        """Each leg's fresh training flights of ``step``."""
        return [
            draw_disturbance(seed, np.arange((step - 1) * d, step * d), self.spec.inertia_spread,
                             0.0, self.legs_params[j], self.configs[j])
            for j, (d, seed) in enumerate(zip(self.draws, self.train_seeds, strict=True))
        ]  # fmt: skip

    def problem(self, fresh):
        legs = tuple(methods.Leg(p, f) for p, f in zip(self.legs_params, fresh, strict=True))
        return methods.Problem(legs, self.bound, self.ref_fns, self.configs, self.spec.weights,
                               self.spec.cvar)  # fmt: skip

    def _fresh_state(self):
        return self.method.init(self.log_gains0, jax.random.key(self.spec.base_seed))

    def init(self, meanwhile: Callable[[], Any] | None = None) -> RunState:
        """Validate the starting gains. Where the method can, the first step's gradient is
        traced and lowered first, then compiled in a thread while the validation sweep
        traces, compiles and flies (:class:`quadjax._base.compiling.Background`): the
        gradient is the longer compilation, and traced before the sweep its Python has the
        interpreter's lock to itself. ``meanwhile`` runs once the sweep has compiled, while
        the gradient's compilation may go on (:func:`quadjax._base.compiling.compile_beside`)."""
        state = self._fresh_state()
        g0 = self.gains_of(self.log_gains0)
        background = None
        prepare = self.method.prepare
        if prepare is not None and self.spec.adversary is None:
            self.drawn[1] = self.step_draws(1)
            t = time.perf_counter()
            compile_first = prepare(state, self.problem(self.drawn[1]))

            def compile_first_step():
                compile_first()
                self.traced_s = time.perf_counter() - t

            background = Background(compile_first_step)
        try:
            start_vals = self.validator.sweeps(g0, while_compiling=Beside(None, meanwhile))
        finally:
            if background is not None:
                background.join()
        refs = energy_refs(start_vals)
        best = Best(mean_score(start_vals, refs), 0, g0)
        row = _row(0, None, best.score, g0, self.names)
        row.update(train_diverged=None, flights=0, step_s=None, wall_s=0.0, tail_diverged=None)
        return RunState(0, state, None, [row], best, refs,
                        val_flights=self.spec.val_count * len(self.scs))  # fmt: skip

    def restore(self, path: Path) -> RunState:
        """The state a checkpoint saved (a clean error where it belongs to another run)."""
        adv = self.spec.adversary
        template = None if adv is None else [_first(d, adv.count) for d in self.step_draws(1)]
        state, meta, starts = ckpt.load(path, self._fresh_state(), self.fingerprint, template)
        score, step, gains = meta["best"]
        best = Best(score, step, self.controller.gains(
            **{k: np.asarray(v, np.float64) for k, v in gains.items()}))  # fmt: skip
        return RunState(meta["step"], state, starts, meta["history"], best, meta["energy_refs"],
                        meta["compile_s"], meta["t_steps"], meta["wall_s"], meta["flights"],
                        meta["val_flights"])  # fmt: skip

    def _hardened(self, rs: RunState, fresh: list):
        """An adversarial step's batches: the fresh flights and the hardened ones."""
        adv = self.spec.adversary
        assert adv is not None  # an adversarial run's step
        starts = rs.starts if rs.starts is not None else [_first(f, adv.count) for f in fresh]
        now = self.method.current(rs.method_state)
        p_now = [lp._replace(gains=with_log_gains(lp.gains, now)) for lp in self.legs_params]
        hard = [harden(p, st, self.spreads, adv, ref_fn=r, config=c)[0]
                for p, st, r, c in zip(p_now, starts, self.ref_fns, self.configs, strict=True)]  # fmt: skip
        return [concat(f, h) for f, h in zip(fresh, hard, strict=True)]

    def step(self, rs: RunState, t_run: float, wall0: float) -> tuple:
        """One optimisation step after ``rs``: ``(next RunState, info, val, tail)``."""
        spec, adv, step = self.spec, self.spec.adversary, rs.step + 1
        fresh = self.drawn.pop(step) if step in self.drawn else self.step_draws(step)
        t0 = time.perf_counter()
        if adv is not None:
            fresh = self._hardened(rs, fresh)
        key = jax.random.fold_in(jax.random.key(spec.base_seed), step)
        state, info = self.method.step(rs.method_state, key, self.problem(fresh))
        dt_step = time.perf_counter() - t0
        flights, starts = rs.flights + spec.batch, rs.starts
        if adv is not None:  # the hardened flights, and the ascent's gradient flights
            flights += (1 + adv.steps) * adv.count * len(self.scs)
            edges = np.cumsum([0] + [f.batch_shape[0] for f in fresh])
            starts = [worst_starts(f, info.costs[a:b], adv.count)
                      for f, a, b in zip(fresh, edges[:-1], edges[1:], strict=True)]  # fmt: skip
        compile_s = dt_step if step == 1 else rs.compile_s
        t_steps = rs.t_steps if step == 1 else [*rs.t_steps, dt_step]
        gains = self.gains_of(self.method.current(state))
        val, tail, best, val_flights = None, None, rs.best, rs.val_flights
        if step % spec.val_every == 0 or step == spec.steps:
            val = self.validator.score(gains, rs.refs)
            val_flights += spec.val_count * len(self.scs)
            if val < best.score and order_ok(_host(gains), self.bound):
                if spec.tail_count:  # the tail screen
                    tail = self.validator.tail_losses(gains)
                    val_flights += spec.tail_count * len(self.scs)
                if not tail:
                    best = Best(val, step, gains)
        row = _row(step, info, val, gains, self.names)
        wall = wall0 + time.perf_counter() - t_run
        row.update(train_diverged=info.diverged, flights=flights, step_s=dt_step, wall_s=wall,
                   tail_diverged=tail)  # fmt: skip
        nxt = RunState(step, state, starts, [*rs.history, row], best, rs.refs, compile_s,
                       t_steps, wall, flights, val_flights)  # fmt: skip
        return nxt, info, val, tail

    def result(self, rs: RunState, wall_s: float) -> TuneResult:
        r = order_ratios(_host(rs.best.gains))
        order = None if r is None else {
            "ratio": np.asarray(r, np.float64).tolist(), "bound": np.asarray(self.bound).tolist()
        }  # fmt: skip
        return TuneResult(
            gains=rs.best.gains, names=self.names, history=rs.history, best_step=rs.best.step,
            compile_s=rs.compile_s, step_s=float(np.mean(rs.t_steps)) if rs.t_steps
            else float("nan"), method=self.spec.method,
            scenarios=tuple(s.number for s in self.scs), order=order, flights=rs.flights,
            wall_s=wall_s, val_flights=rs.val_flights, best_score=rs.best.score,
            quick_compile=self.quick, traced_s=self.traced_s,
        )  # fmt: skip


def _check_tune_inputs(scenarios, spec, checkpoint, resume) -> tuple:
    """The scenarios as a tuple, after the checks of :func:`tune`'s arguments."""
    if not isinstance(spec, TuneSpec):
        fail("spec", spec, "a quadjax.TuneSpec")
    scs = (scenarios,) if isinstance(scenarios, Scenario) else tuple(scenarios)
    if not scs or not all(isinstance(s, Scenario) for s in scs):
        fail("scenarios", scenarios, "a Scenario or a list of them")
    for s in scs:
        check_gradient_duration(s.config)
    if any(s.config.controller != scs[0].config.controller for s in scs):
        fail("scenarios", [s.config.controller for s in scs], "scenarios with one controller")
    controller = get_controller(scs[0].config.controller)
    for n in spec.names or controller.tunable:
        if n not in controller.gains._fields:
            fail("names", n, f"gain names of the {controller.name} controller among "
                 f"{', '.join(controller.gains._fields)}")  # fmt: skip
    if resume and checkpoint is None:
        fail("resume", resume, "a checkpoint path to resume from")
    return scs


def tune(
    scenarios: Scenario | Sequence[Scenario],
    spec: TuneSpec = TuneSpec(),
    *,
    progress: bool = False,
    checkpoint: Path | str | None = None,
    resume: bool = False,
    on_step: Callable[[int], None] | None = None,
    meanwhile: Callable[[], Any] | None = None,
) -> TuneResult:
    """Tune ``spec.names`` of the controller's gains on ``scenarios`` (one, or a mixture
    whose every step draws from each; they share the controller and the gains); see
    :mod:`quadjax.analysis.tuning`. With ``checkpoint`` (a file path) the run is saved after every
    step and ``resume`` continues it to the same result. ``on_step(step)`` runs after each
    step's checkpoint; ``meanwhile`` once the starting gains' validation has compiled,
    beside the first gradient's compilation (the command imports its figures' code there).
    """
    run = TuningRun(_check_tune_inputs(scenarios, spec, checkpoint, resume), spec)
    path = None if checkpoint is None else Path(checkpoint)
    rs = run.restore(path) if resume and path is not None else run.init(meanwhile)
    wall0 = rs.wall_s
    bar = Progress(spec.steps, progress, unit="step")
    bar.update(rs.step)
    t_run = time.perf_counter()
    while rs.step < spec.steps:
        rs, info, val, tail = run.step(rs, t_run, wall0)
        if path is not None:
            ckpt.save(path, rs.method_state, rs.meta(run.fingerprint), rs.starts)
        text = f", val {val:.4f}" if val is not None else ""
        text += f", tail {tail} lost" if tail is not None else ""
        text += f", |grad| {info.grad_norm:.3g}" if info.grad_norm is not None else ""
        bar.update(1, text=f": train loss {info.loss:.4f}{text}")
        if on_step is not None:
            on_step(rs.step)
    bar.close()
    return run.result(rs, wall0 + time.perf_counter() - t_run)


def short_run(spec: TuneSpec, configs: Sequence) -> bool:
    """Whether a run of ``spec`` on legs of these training ``configs`` is short enough for
    its step to compile with :data:`~quadjax._base.compiling.QUICK_COMPILE_OPTIONS`: its gradient's
    flight-steps over the run, the hardened flights (which join each leg's batch) included,
    against :func:`~quadjax._base.compiling.quick_compile_pays`."""
    hardened = 0 if spec.adversary is None else spec.adversary.count
    draws = _split(spec.draws_per_step, len(configs))
    return quick_compile_pays(spec.steps * sum(
        (d + hardened) * c.n_steps for d, c in zip(draws, configs, strict=True)))  # fmt: skip


def step_flights_per_device(spec: TuneSpec, n_legs: int, n_devices: int) -> int:
    """The most flights one device differentiates in a step of ``spec`` on ``n_legs``
    scenarios: a leg's draws and its hardened flights, divided over the devices where the
    step is split over them (:func:`quadjax.analysis.tuning.methods.splits_over`). The tuning
    command sizes its loops' compilation from it (:func:`quadjax._base.compiling.step_loops_flag`)."""
    hardened = 0 if spec.adversary is None else spec.adversary.count
    sizes = [d + hardened for d in _split(spec.draws_per_step, n_legs)]
    return max(sizes) // n_devices if methods.splits_over(sizes, n_devices) else max(sizes)


def _first(d, k: int):
    """The first ``k`` flights of a batch."""
    return dist.take(d, jnp.arange(k))
