"""The Python API that notebooks and the CLI use: simulate a scenario, get a flight back."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from quadjax._base.sharding import free_bytes
from quadjax._base.validation import ValidationError, check_seed, fail
from quadjax.analysis import statistics
from quadjax.analysis.falsification import MARGINS, WorstCase, WorstCaseSpec, search
from quadjax.app import inputs, reports
from quadjax.loop import disturbance as dist
from quadjax.loop.closed_loop import Metrics, Sample, rollout_jit
from quadjax.loop.disturbance import Disturbance
from quadjax.loop.scenarios import RECORD_DT, Scenario, build  # noqa: F401 - build is the API's
from quadjax.params import as_arrays


class Flight(NamedTuple):
    """One simulated flight: the recorded trajectory, its metrics and what produced it."""

    samples: Sample  # numpy arrays with a leading time axis
    metrics: Metrics  # numpy scalars
    scenario: Scenario
    seed: int | None  # the gust seed (None: a given disturbance)
    disturbance: Disturbance | None = None  # the random inputs it flew, when given

    def arrays(self) -> dict:
        """The trajectory as a flat dict of arrays (the keys of ``trajectory.npz``)."""
        return {k: np.asarray(v) for k, v in self.samples._asdict().items()}

    def summary(self) -> dict:
        """The metrics as plain Python values, named and ordered as :data:`quadjax.loop.metrics.TABLE`
        (the columns of a sweep's metrics.csv), with the controller; a non-finite value is None."""
        return statistics.to_python(self.metrics, self.scenario.config.controller)


def simulate(
    scenario: int | Scenario = 1,
    *,
    seed: int = 0,
    disturbance: Disturbance | None = None,
    **overrides,
) -> Flight:
    """Simulate one flight of ``scenario`` (1, 2, 3 or a :class:`Scenario`).

    Keyword overrides: ``duration``, ``dt``, ``gains``, ``params``, ``record_every`` and any
    :class:`~quadjax.params.SimConfig` field. ``seed`` picks the gust (scenario 2); or
    ``disturbance`` (one flight's :class:`~quadjax.loop.disturbance.Disturbance`, a worst case's
    say) gives every random input and the plant's factors instead. Changing gains, initial
    conditions, reference parameters, the seed or the disturbance never recompiles.
    """
    sc = build(scenario, **overrides)
    check_recording(sc.config)
    params = as_arrays(sc.params)
    inputs: Any
    flown_seed: int | None
    if disturbance is None:
        flown_seed, inputs = check_seed(seed), jax.random.key(check_seed(seed))
    else:
        dist.check(disturbance, params, sc.config)
        if disturbance.batch_shape != ():
            fail("disturbance", disturbance.batch_shape, "one flight's (batch shape ())")
        flown_seed, inputs = None, disturbance
    _, samples, metrics = rollout_jit(params, inputs, sc.ref_fn, sc.config)
    to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)  # noqa: E731
    return Flight(to_np(samples), to_np(metrics), sc, flown_seed, disturbance)


#: Memory a recorded instant takes from the flight to its files: 33 numbers (a
#: :class:`~quadjax.loop.closed_loop.Sample`) at 8 bytes, 8 times over (the device's record,
#: the host's copy, the figures' float64 series, the npz being written).
RECORD_BYTES = 33 * 8 * 8


def check_recording(config):
    """A recorded flight whose samples fit in half the free memory; else the error names
    ``duration`` and the longest flight this machine records."""
    if not config.record_every:
        return
    records = config.n_steps // config.record_every + 1
    free = free_bytes()
    if records * RECORD_BYTES > free // 2:
        longest = free // 2 // RECORD_BYTES * config.record_every * config.dt
        fail("duration", config.duration, f"at most {longest:.0f} s for a recorded flight on "
             f"this machine ({free / 2**30:.1f} GiB free, one sample every "
             f"{config.record_every * config.dt:g} s; a sweep records none)")  # fmt: skip


def from_settings(settings: dict, source: str = "flight settings") -> Scenario:
    """The scenario that :func:`quadjax.app.inputs.flight_settings` describes (a worst case's
    ``flight``), built and validated like any other."""
    try:
        number, kwargs = inputs.build_kwargs_from_settings(settings, source)
        return build(number, **kwargs)
    except ValidationError as e:  # name the file's entry, never a flag the user did not give
        if str(e).startswith(source):
            raise ValidationError(str(e)) from None
        where = f".{e.field}" if e.field else ""
        raise ValidationError(f"{source}: flight{where}: {e}") from None


def worst_case(scenario: int | Scenario, spec: WorstCaseSpec | None = None, *,
               progress: bool = False) -> WorstCase:  # fmt: skip
    """The disturbance inside the sweep's box and the ball ``||u|| <= spec.beta`` that
    drives ``spec.margin`` highest (:mod:`quadjax.analysis.falsification`). The returned margin,
    flag and metrics are those of flying it alone (:func:`simulate` with ``disturbance``),
    so a replay reproduces them exactly."""
    sc = scenario if isinstance(scenario, Scenario) else build(scenario)
    spec = WorstCaseSpec() if spec is None else spec
    found = search(sc, spec, progress=progress)
    flight = simulate(sc, disturbance=found.disturbance, record_every=0)
    return found._replace(
        margin=float(MARGINS[spec.margin].of(flight.metrics)),
        diverged=bool(flight.metrics.diverged), metrics=flight.summary(),
    )  # fmt: skip


def plot_flight(flight: Flight, out_dir=None) -> dict:
    """The paper's figures of a flight (:func:`quadjax.app.plotting.flight_figures`); saved as
    ``<out_dir>/<name>.png`` if given (and then closed)."""
    from quadjax.app import plotting  # deferred: matplotlib loads only when a figure is asked for

    sc = flight.scenario
    figs = plotting.flight_figures(flight.arrays(), sc.number, sc.config.wind)
    if out_dir is not None:
        reports.save_figures(figs, out_dir)
    return figs
