"""Checks of whole parameter sets at the public entry points (the API functions and the
CLI), and gains given as a mapping. Each model module checks its own parameters
(:func:`quadjax.models.battery.check_battery`, :func:`quadjax.models.wind.check_wind`); this module
combines them with the checks of the plant, the initial conditions and a controller's
gains. Every error is a :class:`~quadjax._base.validation.ValidationError` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from quadjax._base.validation import (
    ValidationError,
    check_keys,
    check_positive,
    check_range,
    fail,
)
from quadjax.models.battery import check_battery
from quadjax.models.controllers import Controller, get_controller
from quadjax.models.vehicles import check_vehicle
from quadjax.models.wind import check_wind
from quadjax.params import SUBSYSTEMS, Params, PhysParams, Realism, SimConfig

#: The largest gain accepted: far above any gain that flies (the defaults are at most 225)
#: and far below float32's overflow, so no gain turns to inf in the flight.
GAIN_MAX = 1e6
#: The largest sensor-noise standard deviations: pi rad for an angle, 100 m for a position;
#: noise beyond them is no sensor.
NOISE_MAX = (np.pi, np.pi, np.pi, 100.0, 100.0, 100.0)


def check_gains(gains, controller: Controller, source="gains"):
    """Every gain of ``controller``'s gains pytree: the shape of its default, finite, and
    positive or non-negative as the controller declares."""
    defaults = controller.gains()
    for name in controller.gains._fields:
        shape = np.shape(getattr(defaults, name))
        try:
            arr = np.asarray(getattr(gains, name), dtype=float)
        except (TypeError, ValueError):
            fail(f"{source}.{name}", getattr(gains, name), f"numbers of shape {shape}")
        if arr.shape != shape:
            fail(f"{source}.{name}", arr.tolist(),
                 f"an array of shape {shape} (phi, theta, psi, z, x, y)")  # fmt: skip
        if not np.all(np.isfinite(arr)) or not np.all(np.abs(arr) <= GAIN_MAX):
            fail(f"{source}.{name}", arr.tolist(), f"finite numbers of size at most {GAIN_MAX:g}")
        if name in controller.positive and not np.all(arr > 0):
            fail(f"{source}.{name}", arr.tolist(), "positive numbers (> 0)")
        if name in controller.nonnegative and not np.all(arr >= 0):
            fail(f"{source}.{name}", arr.tolist(), "non-negative numbers (>= 0)")


def gains_from_mapping(d, controller: Controller, base=None, source="gains"):
    """``controller``'s gains with the entries of ``d`` (any subset of its gain names)
    replaced; an unknown key names the controller and its valid keys."""
    base = controller.gains() if base is None else base
    if isinstance(d, controller.gains):
        gains = d
    elif isinstance(d, Mapping):
        names = controller.gains._fields
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValidationError(
                f"{source}: unknown key {unknown[0]!r} for the {controller.name} controller: "
                f"expected any of {', '.join(names)}",
                f"{source}.{unknown[0]}",
            )
        changes = {}
        for key, value in d.items():
            try:
                changes[key] = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                fail(f"{source}.{key}", value, "a list of numbers")
        gains = base._replace(**changes)
    else:
        fail(source, type(d).__name__,
             f"a {controller.gains.__name__} or a mapping of gain names to arrays")  # fmt: skip
    check_gains(gains, controller, source)
    return gains


def check_phys(p, source="plant"):
    for name in PhysParams._fields:  # every plant constant is positive
        check_positive(f"{source}.{name}", getattr(p, name))


def check_realism(r: Realism, source="realism"):
    """Sensor-noise standard deviations (6 finite numbers >= 0, [rad, m]), a sensor period and
    a rotor time constant in (0, 1] s."""
    std = np.asarray(r.sensor_std, dtype=float)
    if std.shape != (6,) or not np.all(np.isfinite(std)) or not np.all(std >= 0):
        fail(f"{source}.sensor_std", std.tolist(),
             f"6 finite numbers >= 0 ({', '.join(SUBSYSTEMS)}) [rad, m]")  # fmt: skip
    for name, v, hi in zip(SUBSYSTEMS, std, NOISE_MAX, strict=True):
        if v > hi:
            unit = "rad" if hi < 10 else "m"
            fail(f"{source}.{name}", float(v), f"a standard deviation in [0, {hi:.4g}] {unit}")
    check_range(f"{source}.rotor_tau", r.rotor_tau, 0.0, 1.0, lo_open=True, hi_open=False)
    check_range(f"{source}.sensor_period", r.sensor_period, 0.0, 1.0, lo_open=True, hi_open=False)


def realism_from_dict(d, source="sensor noise") -> Realism:
    """Sensor noise from a mapping of any subset of the channel names (per-channel standard
    deviations: phi, theta, psi [rad], z, x, y [m]) and ``period`` (the sensor's sample
    period [s]); the rest keep the cited defaults (:class:`~quadjax.params.Realism`)."""
    check_keys(d, source, (*SUBSYSTEMS, "period"))
    std = np.array(Realism().sensor_std, dtype=float)
    for name, value in d.items():
        v = value if isinstance(value, (int, float)) and not isinstance(value, bool) else None
        if v is None or not np.isfinite(v) or v < 0:
            fail(f"{source}.{name}", value, "a finite number >= 0 [rad, m or s]")
        if name != "period":
            std[SUBSYSTEMS.index(name)] = v
    r = Realism(sensor_std=std, sensor_period=float(d.get("period", Realism().sensor_period)))
    check_realism(r, source)
    return r


#: The longest flight a gradient is taken through (tuning, the worst-case search, FORM,
#: sensitivities) [s]: the backward pass keeps a state per block of steps, so its memory
#: and time grow with the length, and a gradient through hours of chaotic gusts says
#: nothing a shorter one does not.
GRADIENT_DURATION_MAX = 3600.0


def check_gradient_duration(config: SimConfig):
    """A flight short enough for a gradient through it (:data:`GRADIENT_DURATION_MAX`)."""
    if config.duration > GRADIENT_DURATION_MAX:
        fail("duration", config.duration, f"at most {GRADIENT_DURATION_MAX:g} s for a flight "
             "that a gradient goes through (tuning, worst cases, sensitivities, FORM)")  # fmt: skip


def check_params(params: Params, config: SimConfig):
    """Validate a whole :class:`~quadjax.params.Params` (concrete values) for ``config``."""
    check_phys(params.plant, "plant")
    check_phys(params.nominal, "nominal")
    check_vehicle(params.nominal, "vehicle")  # the vehicle the controller is told of
    check_gains(params.gains, get_controller(config.controller))
    check_wind(params.wind)
    check_battery(params.battery, config.battery_extraction)
    check_realism(params.realism)
    for name in ("x1", "x2", "x1hat", "x2hat"):
        arr = np.asarray(getattr(params.init, name), dtype=float)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            fail(f"init.{name}", arr.tolist(), "6 finite numbers (phi, theta, psi, z, x, y)")


def gains_to_dict(gains) -> dict:
    """Every gain of a gains pytree as a list of floats (finite)."""
    out = {}
    for n in gains._fields:
        vals = np.asarray(getattr(gains, n), dtype=float).tolist()
        if not np.all(np.isfinite(vals)):
            fail(f"gains.{n}", vals, "finite numbers")
        out[n] = vals
    return out
