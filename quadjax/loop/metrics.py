r"""Every per-flight metric, defined once: name, unit, how it accumulates, how it finalises.

:data:`TABLE` is the one list. :class:`Metrics` (the rollout's result), metrics.csv,
summary.json, :meth:`quadjax.app.api.Flight.summary` and the CLI printout all take their
names, units and order from it, so adding a metric is one :class:`Metric` entry (plus, if
it needs a running sum of its own, its ``acc``). The names are those of metrics.csv.

Accumulation runs once per step on the step's :class:`~quadjax.loop.closed_loop.Sample` (the
instant t_k): errors are ``(x, y, z, yaw)`` of the true pose against the reference; the
*window* is t >= ``t_window`` (:func:`t_window`). Shared running sums (those several
metrics use) are in :data:`SHARED`.

Layout (:mod:`quadjax._base.layout`): a running value is ``core + batch`` (``(4, *batch)`` for the
squared errors), and a finalised metric has the batch shape.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax._base import numerics
from quadjax._base.numerics import array_module, sum0
from quadjax.models import battery


def t_window(config) -> float:
    """Start of the metrics window: ``t_transient``, but at most half the flight."""
    return min(config.t_transient, 0.5 * config.duration)


class StepQuantities(NamedTuple):
    """What the accumulators read at one step (derived once from the sample)."""

    err: jax.Array  # (4, *batch) x, y, z, yaw error [m, m, m, rad]
    pos_err: jax.Array  # batch: Euclidean position error [m]
    in_window: jax.Array  # () bool (the time is shared by the batch)
    w: jax.Array  # () in_window as a float
    power: jax.Array  # batch: rotor power [W]
    forces: jax.Array  # (4, *batch) realised rotor forces [N]
    att: jax.Array  # (3, *batch) true attitude [rad]
    hover: jax.Array  # batch or (): hover force per rotor, m g / 4 [N]
    tilt_ratio: jax.Array  # batch: max(|roll|, |pitch|) / max_tilt (1: flipped)
    dt: float


def quantities(sample, params, config) -> StepQuantities:
    err = jnp.concatenate([sample.pos - sample.pos_ref, (sample.att[2] - sample.att_ref[2])[None]])
    in_window = sample.t >= t_window(config) - 0.5 * config.dt
    return StepQuantities(
        err, jnp.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2), in_window, in_window.astype(err.dtype),
        sample.power, sample.forces, sample.att, params.plant.m * params.plant.g / 4,
        jnp.maximum(jnp.abs(sample.att[0]), jnp.abs(sample.att[1])) / config.max_tilt, config.dt,
    )  # fmt: skip


class Acc(NamedTuple):
    """A running value: its initial value (given the float dtype) and its update."""

    init: Callable  # init(dtype, batch_shape) -> array
    update: Callable  # update(value, q: StepQuantities) -> value


def _zeros(shape=(), dtype=None):
    return lambda dt, batch: jnp.zeros(tuple(shape) + tuple(batch), dtype or dt)


def _const(v):
    return lambda dt, batch: jnp.full(batch, v, dt)


def _kahan(f):
    """A compensated running sum of f(q): the value is (sum, compensation), see
    :func:`quadjax._base.numerics.kahan_add` (energies over hours of flight in float32)."""

    def update(a, q):
        total, comp = numerics.kahan_add(a[0], a[1], f(q))
        return jnp.stack([total, comp])

    return Acc(_zeros((2,)), update)


#: Sharpness of :data:`FLIP_INDEX`'s smooth maximum over time (per unit of the tilt ratio).
FLIP_SHARPNESS = 100.0


def _soft_max_over_time(f, k=FLIP_SHARPNESS):
    """Running (max m, sum of exp(k (f - m))) of f(q): a log-sum-exp over the flight that
    never overflows. Either the new value or the old maximum is the new maximum, so one
    exponential, of -k |f - m|, updates the sum."""

    def update(a, q):
        m, s = a[0], a[1]
        v = f(q)
        e = jnp.exp(-k * jnp.abs(v - m))
        return jnp.stack([jnp.maximum(m, v), jnp.where(v > m, s * e + 1.0, s + e)])

    return Acc(_zeros((2,)), update)


def _flip_index(c: Final):
    """(1/k) log(mean_t exp(k r_t)) of the tilt ratio r; a diverged flight counts 1 at least
    (it is frozen at the start of the block in which it diverged)."""
    m, s = c.acc["flip_index"][0], c.acc["flip_index"][1]
    n = jnp.maximum(c.acc["n_all"], 1).astype(m.dtype)
    soft = m + jnp.log(jnp.maximum(s, 1e-30) / n) / FLIP_SHARPNESS
    return jnp.where(c.diverged, jnp.maximum(soft, 1.0), soft)


def _windowed_max(f):
    return Acc(_zeros(), lambda a, q: jnp.where(q.in_window, jnp.maximum(a, f(q)), a))


SHARED = {
    "sq_err": Acc(_zeros((4,)), lambda a, q: a + q.w * q.err**2),  # in the window
    "sq_err_all": Acc(_zeros((4,)), lambda a, q: a + q.err**2),  # over the flight
    # step counts as integers (a float32 count stops at 2^24 steps, 4.7 h at 1 ms)
    "n_window": Acc(_zeros(dtype=jnp.int32), lambda a, q: a + q.in_window.astype(jnp.int32)),
    "n_all": Acc(_zeros(dtype=jnp.int32), lambda a, q: a + 1),  # steps flown (stops when frozen)
    "energy_window": _kahan(lambda q: q.w * q.power * q.dt),
}


class Final(NamedTuple):
    """What a metric's finalise sees: the running values and the flight's end state."""

    acc: dict
    battery: battery.BatteryState
    battery_model: battery.BatteryModel
    diverged: jax.Array
    dt: float


def _rms(i):
    def f(c: Final):
        a = c.acc
        dtype = a["sq_err"].dtype
        n = jnp.maximum(a["n_window"], 1).astype(dtype)
        n_all = jnp.maximum(a["n_all"], 1).astype(dtype)
        # a flight frozen (diverged) before the window opened reports its rms over the steps
        # it flew instead of a meaningless 0
        return jnp.where(
            a["n_window"] > 0, jnp.sqrt(a["sq_err"][i] / n), jnp.sqrt(a["sq_err_all"][i] / n_all)
        )

    return f


def _mean_power(c: Final):
    e = c.acc["energy_window"][0]
    return e / (jnp.maximum(c.acc["n_window"], 1).astype(e.dtype) * c.dt)


def _endurance(c: Final):
    return battery.endurance(c.battery_model, _mean_power(c), valid=~c.diverged) / 60.0


class Metric(NamedTuple):
    name: str  # column of metrics.csv, key of summary.json and Flight.summary()
    unit: str
    doc: str
    finalise: Callable  # finalise(c: Final) -> () array
    acc: Acc | None = None  # its own running value, kept under its name
    kind: type = float  # float or bool


def _own(c: Final, name):
    return c.acc[name]


def _metric_own(name, unit, doc, acc, post=lambda x: x):
    return Metric(name, unit, doc, lambda c: post(_own(c, name)), acc)


_AXES = ("x", "y", "z", "yaw")
_AXIS_UNIT = ("m", "m", "m", "rad")


def _sum(f):
    """A running sum of f(q) over the flight."""
    return Acc(_zeros(), lambda a, q: a + f(q))


def _max(f):
    """A running max of f(q) over the flight."""
    return Acc(_zeros(), lambda a, q: jnp.maximum(a, f(q)))


def _axes(metric):
    """One entry per error axis (x, y, z, yaw)."""
    return tuple(metric(i, a, u) for i, (a, u) in enumerate(zip(_AXES, _AXIS_UNIT, strict=True)))


def _min0(x):
    return jnp.minimum(jnp.minimum(x[0], x[1]), jnp.minimum(x[2], x[3]))


def _max0(x):
    return jnp.maximum(jnp.maximum(x[0], x[1]), jnp.maximum(x[2], x[3]))


def _abs_err(i):
    return lambda q: jnp.abs(q.err[i])


TABLE: tuple[Metric, ...] = (
    *_axes(lambda i, a, u: Metric(f"rms_{a}", u, f"rms {a} error in the window", _rms(i))),
    *_axes(
        lambda i, a, u: _metric_own(
            f"max_err_{a}", u, f"max |{a} error| in the window", _windowed_max(_abs_err(i))
        )
    ),
    _metric_own(
        "max_pos_err", "m", "max Euclidean position error in the window",
        _windowed_max(lambda q: q.pos_err),
    ),
    _metric_own(
        "max_roll_deg", "deg", "max |roll| over the flight",
        _max(lambda q: jnp.abs(q.att[0])), jnp.degrees,
    ),
    _metric_own(
        "max_pitch_deg", "deg", "max |pitch| over the flight",
        _max(lambda q: jnp.abs(q.att[1])), jnp.degrees,
    ),
    _metric_own(
        "energy_j", "J", "rotor energy over the flight",
        _kahan(lambda q: q.power * q.dt), lambda a: a[0],
    ),
    Metric("mean_power_w", "W", "mean rotor power in the window", _mean_power),
    Metric(
        "tracking_cost", "m^2 s", "integral of |e_pos|^2 + e_yaw^2 over the window",
        lambda c: sum0(c.acc["sq_err"]) * c.dt,
    ),
    _metric_own(
        "effort", "N^2 s", "integral of sum_j (F_j - m g / 4)^2 over the flight",
        _sum(lambda q: sum0((q.forces - q.hover) ** 2) * q.dt),
    ),
    _metric_own(
        "tilt_cost", "rad^2 s", "integral of roll^2 + pitch^2 over the flight",
        _sum(lambda q: (q.att[0] ** 2 + q.att[1] ** 2) * q.dt),
    ),
    _metric_own(
        "force_min_n", "N", "smallest rotor force over the flight",
        Acc(_const(jnp.inf), lambda a, q: jnp.minimum(a, _min0(q.forces))),
    ),
    _metric_own(
        "force_max_n", "N", "largest rotor force over the flight",
        Acc(_const(-jnp.inf), lambda a, q: jnp.maximum(a, _max0(q.forces))),
    ),
    Metric(
        "soc_final", "%", "state of charge at the end",
        lambda c: battery.soc(c.battery_model, c.battery.it),
    ),
    Metric("voltage_final_v", "V", "pack voltage at the end", lambda c: c.battery.voltage),
    Metric("battery_empty", "", "the pack reached its cut-off", lambda c: c.battery.empty, kind=bool),
    Metric(
        "endurance_min", "min",
        "minutes to the cut-off from a full pack at mean_power_w (battery alone; NaN if diverged)",
        _endurance,
    ),
    Metric(
        "flip_index", "",
        "smooth max over the flight of max(|roll|, |pitch|) / max_tilt: (1/k) log mean_t "
        "exp(k r), k = 100; 1 or more: flipped or diverged (a smooth distance to divergence)",
        _flip_index, _soft_max_over_time(lambda q: q.tilt_ratio),
    ),
    Metric(
        "diverged", "", "the flight turned non-finite, left the bound or flipped",
        lambda c: c.diverged, kind=bool,
    ),
)  # fmt: skip

NAMES = tuple(m.name for m in TABLE)
#: Per-flight labels that go with the metrics everywhere they are written (metrics.csv,
#: summary.json's ``metrics``, ``Flight.summary()``): which controller flew.
LABELS = ("controller",)
UNITS = {m.name: m.unit for m in TABLE}
ACCUMULATORS = {**SHARED, **{m.name: m.acc for m in TABLE if m.acc is not None}}


class _MetricsFields(NamedTuple("_MetricsFields", [(n, jax.Array) for n in NAMES])):  # pyright: ignore[reportArgumentType]
    __slots__ = ()


class Metrics(_MetricsFields):
    """One flight's metrics, one field per :data:`TABLE` entry (in its unit), computed in
    the graph; each field has the batch shape."""

    __slots__ = ()

    @property
    def max_tilt(self):
        """The larger of the max roll and pitch [deg]: :func:`max_tilt`."""
        return max_tilt(self)

    @property
    def pos_rms(self):
        """sqrt(rms_x^2 + rms_y^2 + rms_z^2) [m]: :func:`pos_rms`."""
        return pos_rms(self)

    @property
    def rms(self):
        """(..., 4) rms (x, y, z, yaw) errors in the window."""
        return jnp.stack([self.rms_x, self.rms_y, self.rms_z, self.rms_yaw], axis=-1)

    @property
    def max_abs_err(self):
        """(..., 4) max |error| (x, y, z, yaw) in the window."""
        return jnp.stack([self.max_err_x, self.max_err_y, self.max_err_z, self.max_err_yaw], -1)


#: The tracking-error metrics: meaningless once a flight has diverged (it is frozen where it
#: diverged, so its errors stop growing; one frozen at the start flew no step at all).
ERRORS = tuple(
    m.name for m in TABLE if m.name.startswith(("rms_", "max_err_", "max_pos_err", "tracking_"))
)


def as_reported(m):
    """``m`` (numpy or JAX values, any batch shape) as every table and file reports it: a
    diverged flight's tracking errors are NaN (written as nan in csv, null in JSON, beside
    ``diverged``), never the errors of the steps it flew before it was frozen. Only the
    reports apply it (metrics.csv, JSON, printouts): the metrics in the graph and a sweep's
    table (the searches' margins, the losses, the comparisons) keep a diverged flight at
    the errors it flew."""
    nan = lambda x: np.where(np.asarray(m.diverged, bool), np.nan, np.asarray(x, np.float64))  # noqa: E731
    return m._replace(**{n: nan(getattr(m, n)) for n in ERRORS})


def max_tilt(m):
    """The larger of the max roll and pitch [deg] of anything with the metrics' columns as
    attributes (:class:`Metrics`, a DataFrame of metrics.csv): the one place tilt is
    computed from the table."""
    return array_module(m.max_roll_deg).maximum(m.max_roll_deg, m.max_pitch_deg)


def pos_rms(m):
    """sqrt(rms_x^2 + rms_y^2 + rms_z^2) [m], as :func:`max_tilt` reads its columns: the
    one place the position rms is computed from the table."""
    return array_module(m.rms_x).sqrt(m.rms_x**2 + m.rms_y**2 + m.rms_z**2)


class Margin(NamedTuple):
    """A per-flight quantity that a search maximises or a sensitivity differentiates."""

    name: str
    unit: str
    doc: str
    of: Callable  # of(metrics) -> per-flight value (batch shape)


MARGINS = {
    m.name: m
    for m in (
        Margin("max_tilt", "deg", "max(max_roll_deg, max_pitch_deg)", max_tilt),
        Margin("max_pos_err", "m", "max position error after the transient", lambda m: m.max_pos_err),
        Margin("pos_rms", "m", "sqrt(rms_x^2 + rms_y^2 + rms_z^2)", pos_rms),
        Margin("divergence", "", "flip_index: smooth distance to divergence (1: flipped)",
               lambda m: m.flip_index),
    )
}  # fmt: skip


def init(dtype, batch_shape=()) -> dict:
    return {name: a.init(dtype, batch_shape) for name, a in ACCUMULATORS.items()}


def accumulate(acc: dict, sample, params, config) -> dict:
    q = quantities(sample, params, config)
    return {name: a.update(acc[name], q) for name, a in ACCUMULATORS.items()}


def finalise(acc: dict, battery_state, battery_model, diverged, config) -> Metrics:
    c = Final(acc, battery_state, battery_model, diverged, config.dt)
    return Metrics(*(m.finalise(c) for m in TABLE))
