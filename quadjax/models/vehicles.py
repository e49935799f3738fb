"""Vehicles: the airframes quadjax flies, as :class:`~quadjax.params.PhysParams`, and the
checks a vehicle must pass (docs/vehicles.md cites every preset's source).

A vehicle sets both the plant and the controller's nominal model (``Params.plant`` and
``Params.nominal``): a scenario that perturbs its plant (scenario 3's +40 % inertia, a
sweep's spreads) perturbs around the vehicle. A vehicle file is JSON with the field
names of ``PhysParams`` (m, l, ix, iy, iz, ir, b, d, f_max; g optional), checked by
:func:`check_vehicle`:

- every value finite and positive, within bounds wide enough for anything from a 10 g
  micro quadrotor to a 100 kg lifter;
- principal moments of inertia that a rigid body can have: each at most the sum of the
  other two (a 5 % tolerance for measured values);
- rotors that lift it with room to steer: ``4 f_max >= THRUST_MARGIN m g``.
"""

from __future__ import annotations

import math

import numpy as np

from quadjax._base.validation import check_keys, check_range, fail
from quadjax.params import PhysParams

#: The rotors together must give this multiple of the weight: at 1.2 a hovering vehicle
#: keeps 20 % of its thrust for the attitude and position loops (hobby airframes have
#: 2-4, the Crazyflie about 2.1).
THRUST_MARGIN = 1.2
#: How far measured principal moments may break the rigid-body inequality I_z <= I_x + I_y
#: (and its permutations): the Crazyflie's published moments break it by 1 %.
INERTIA_TOLERANCE = 0.05

#: (low, high, unit) of every field: a micro quadrotor of 10 g to a lifter of 100 kg.
BOUNDS = {
    "m": (0.005, 100.0, "kg"), "l": (0.01, 3.0, "m"), "ix": (1e-7, 100.0, "kg m^2"),
    "iy": (1e-7, 100.0, "kg m^2"), "iz": (1e-7, 100.0, "kg m^2"),
    "ir": (1e-12, 1.0, "kg m^2"), "b": (1e-12, 1.0, "N s^2"), "d": (1e-15, 1.0, "N m s^2"),
    "g": (1.0, 30.0, "m/s^2"), "f_max": (1e-3, 5000.0, "N"),
}  # fmt: skip

PRESETS: dict[str, PhysParams] = {
    # the paper's vehicle (Yacef et al. 2016, Table 1)
    "paper": PhysParams(),
    # Crazyflie 2.x: Foerster 2015 (ETH) for mass, arm, inertia and the torque / thrust
    # ratio; Bitcraze's thrust measurements for b and f_max (14.5 g at 2500 rad/s); the
    # rotor inertia is our estimate (a 0.3 g, 46 mm propeller as a rod)
    "crazyflie2": PhysParams(
        m=0.027,
        l=0.046,
        ix=16.6e-6,
        iy=16.6e-6,
        iz=29.3e-6,
        ir=5.3e-8,
        b=2.3e-8,
        d=2.3e-8 * 0.005964552,
        f_max=0.142,
    ),  # fmt: skip
    # a 450 mm quad of 1.5 kg: flyeval.com's "Quadcopter-450mm-1.5kg-7min-DJI" (Quan Quan's
    # group, Beihang), with f_max at 925 rad/s (a 920 kV motor on 4S) and the rotor
    # inertia our estimates (a 12 g, 10-inch propeller as a rod, with the motor's bell)
    "f450": PhysParams(
        m=1.5,
        l=0.255,
        ix=1.745e-2,
        iy=1.745e-2,
        iz=3.175e-2,
        ir=7.5e-5,
        b=1.105e-5,
        d=1.489e-7,
        f_max=9.45,
    ),  # fmt: skip
}

#: The field names a vehicle file holds (g may be left out: 9.81).
FIELDS = PhysParams._fields


def check_vehicle(p: PhysParams, source: str = "vehicle") -> PhysParams:
    """``p`` if it is a vehicle that can fly; else a :class:`ValidationError` naming
    ``source.field`` and the accepted range or relation."""
    for name, (lo, hi, unit) in BOUNDS.items():
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) and not hasattr(v, "dtype"):
            fail(f"{source}.{name}", v, f"a number in [{lo:g}, {hi:g}] {unit}")
        check_range(f"{source}.{name}", float(v), lo, hi, hi_open=False)
    f = {n: float(getattr(p, n)) for n in FIELDS}
    moments = (("ix", "iy", "iz"), ("iy", "iz", "ix"), ("iz", "ix", "iy"))
    for a, b, c in moments:
        if f[a] > (1 + INERTIA_TOLERANCE) * (f[b] + f[c]):
            fail(f"{source}.{a}", f[a], f"at most {b} + {c} = {f[b] + f[c]:.4g} kg m^2 "
                 f"(within {INERTIA_TOLERANCE:.0%}): the principal moments of a rigid body")  # fmt: skip
    weight = f["m"] * f["g"]
    if 4 * f["f_max"] < THRUST_MARGIN * weight:
        fail(f"{source}.f_max", f["f_max"], f"at least {THRUST_MARGIN * weight / 4:.4g} N: "
             f"four rotors must lift {THRUST_MARGIN:g} times the weight m g = {weight:.4g} N")  # fmt: skip
    if not f["d"] / f["b"] < f["l"]:
        fail(f"{source}.d", f["d"], f"a drag coefficient with d / b below the arm l = {f['l']:g} "
             "m (a rotor's yaw torque per newton of thrust)")  # fmt: skip
    return p


#: The AFBC's gains in units of its input u (the law u = Theta phi + eps tanh(z2 / iota) +
#: c2 z2 and the adaptive laws of Theta and eps): they scale as 1 / the channel's input gain.
INPUT_UNIT_GAINS = ("c2", "gamma", "eta")


def input_gains(v: PhysParams) -> np.ndarray:
    """Per channel (phi, theta, psi, z, x, y), the acceleration one unit of the controller's
    input gives at hover: l / I for roll and pitch, (d / b) / Iz for yaw, 1 / m for the
    thrust, and 1 for x and y (their virtual inputs are accelerations per g)."""
    return np.array([v.l / v.ix, v.l / v.iy, v.d / (v.b * v.iz), 1.0 / v.m, 1.0, 1.0])


def similar_gains(gains, vehicle, base: PhysParams | None = None):
    """``gains`` (tuned for ``base``, by default the paper's vehicle) carried to ``vehicle``
    by dynamic similarity: the AFBC's gains in input units (:data:`INPUT_UNIT_GAINS`) are
    scaled by the ratio of the channels' input gains, so that the same tracking errors give
    the same accelerations, and the loop flies ``vehicle`` as it flew ``base`` (up to the
    rotors' limits). The model-based controllers (backstepping, PID, geometric) already
    take the vehicle's nominal model: their gains are returned as they are."""
    v = get_vehicle(vehicle)
    if not all(hasattr(gains, n) for n in INPUT_UNIT_GAINS):
        return gains
    scale = input_gains(PRESETS["paper"] if base is None else base) / input_gains(v)
    return gains._replace(**{n: np.asarray(getattr(gains, n)) * scale for n in INPUT_UNIT_GAINS})


def vehicle_from_dict(d, source: str = "vehicle") -> PhysParams:
    """A vehicle from a mapping with the field names of ``PhysParams`` (all but g
    required), checked by :func:`check_vehicle`."""
    check_keys(d, source, FIELDS, required=[n for n in FIELDS if n != "g"])
    values = {}
    for name, v in d.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            lo, hi, unit = BOUNDS[name]
            fail(f"{source}.{name}", v, f"a number in [{lo:g}, {hi:g}] {unit}")
        values[name] = float(v)
    return check_vehicle(PhysParams(**values), source)


def vehicle_to_dict(p: PhysParams) -> dict:
    """A vehicle as the JSON a vehicle file holds (``quadjax vehicle --show``)."""
    return {n: float(getattr(p, n)) for n in FIELDS}


def get_vehicle(vehicle) -> PhysParams:
    """A preset by name, a ``PhysParams`` or a mapping of its fields, checked."""
    if isinstance(vehicle, PhysParams):
        return check_vehicle(vehicle)
    if isinstance(vehicle, dict):
        return vehicle_from_dict(vehicle)
    if isinstance(vehicle, str) and vehicle in PRESETS:
        return PRESETS[vehicle]
    fail("vehicle", vehicle, f"a preset ({', '.join(PRESETS)}), a JSON file, a PhysParams or "
         "a mapping of its fields")  # fmt: skip
