"""The paper's scenarios (Sec. 5, docs/modelling.md §6) as named configurations.

1. Circle, no disturbance, 60 s.
2. Scenario 1 under the Dryden gust.
3. Spiral, 40 s, plant inertia (Ix, Iy, Iz) +40 %; controller and observer keep the nominal
   model.

Any of them flies another vehicle (:mod:`quadjax.models.vehicles`: the plant and the
nominal model both become the vehicle, and scenario 3's plant keeps its +40 %) and another
reference (hover, waypoints, a function of time): :func:`build`'s ``vehicle`` and
``reference``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

from quadjax._base.validation import fail
from quadjax.loop.checks import check_params, gains_from_mapping
from quadjax.models import reference, vehicles
from quadjax.models.controllers import get_controller
from quadjax.params import REALISM, Gains, Params, PhysParams, SimConfig

SCENARIOS = (1, 2, 3)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A named flight: traced parameters, static config, and the reference function."""

    number: int
    title: str
    params: Params
    config: SimConfig
    ref_fn: Callable = dataclasses.field(compare=False)

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)


def get_scenario(number: int) -> Scenario:
    """The paper's scenario ``number`` (1, 2 or 3) with its default parameters."""
    if isinstance(number, bool) or number not in SCENARIOS:
        fail("scenario", number, f"one of {', '.join(map(str, SCENARIOS))}")
    if number == 3:
        params = Params(plant=PhysParams().scale_inertia(1.4), reference=reference.SpiralParams())
        return Scenario(
            3, "Spiral, inertia +40 % (plant only)", params, SimConfig(duration=40.0),
            reference.spiral,
        )  # fmt: skip
    params = Params(reference=reference.CircleParams())
    if number == 1:
        return Scenario(1, "Circle, no disturbance", params, SimConfig(), reference.circle)
    return Scenario(2, "Circle under Dryden gusts", params, SimConfig(wind=True), reference.circle)


RECORD_DT = 0.01  # default recording interval [s]


def build(
    scenario: int | Scenario = 1,
    *,
    duration: float | None = None,
    dt: float | None = None,
    gains: Gains | Mapping | None = None,
    params: Params | None = None,
    record_every: int | None = None,
    vehicle=None,
    reference=None,
    **config_changes,
) -> Scenario:
    """A validated scenario with the given overrides (nothing is compiled here).

    ``gains`` is the controller's gains pytree or a mapping of gain names to arrays (any
    subset, as in a gains file); other keywords are :class:`~quadjax.params.SimConfig`
    fields. Switching ``controller`` without ``gains`` takes that controller's defaults.
    ``vehicle``: a preset name of :data:`quadjax.models.vehicles.PRESETS`, a ``PhysParams``
    or a mapping of its fields (:func:`with_vehicle`). ``reference``: ``"scenario"`` (its
    own, the default), ``"hover"``, a :class:`~quadjax.models.reference.WaypointParams`, or
    a pair ``(fn, params)`` of a function of time (:func:`with_reference`).
    Bad input raises :class:`~quadjax._base.validation.ValidationError` naming the field.
    """
    sc = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
    if not isinstance(sc, Scenario):
        fail("scenario", scenario, "1, 2, 3 or a Scenario")
    changes = dict(config_changes)
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(SimConfig)})
    if unknown:
        fail(unknown[0], changes[unknown[0]], "a SimConfig field (or duration, dt, gains, "
             "params, record_every)")  # fmt: skip
    if duration is not None:
        changes["duration"] = duration
    if dt is not None:
        changes["dt"] = dt
    cfg = sc.config.replace(**changes) if changes else sc.config
    if record_every is None and "record_every" not in changes:
        record_every = max(1, int(round(RECORD_DT / cfg.dt)))
    if record_every is not None:
        cfg = cfg.replace(record_every=record_every)
    controller = get_controller(cfg.controller)
    p = sc.params if params is None else params
    if not isinstance(p, Params):
        fail("params", type(p).__name__, "a quadjax.Params")
    if not isinstance(p.gains, controller.gains):
        p = p._replace(gains=controller.gains())
    if gains is not None:
        p = p._replace(gains=gains_from_mapping(gains, controller, base=p.gains))
    sc = sc.replace(params=p)
    if vehicle is not None:
        sc = with_vehicle(sc, vehicle)
    if reference is not None:
        sc = with_reference(sc, reference)
    check_params(sc.params, cfg)
    return sc.replace(config=cfg)


def with_vehicle(sc: Scenario, vehicle) -> Scenario:
    """``sc`` flown by ``vehicle``: its plant and nominal model, with the scenario's own
    perturbation of the plant kept (scenario 3: inertia x 1.4 of the nominal)."""
    v = vehicles.get_vehicle(vehicle)
    p = sc.params
    ratio = [float(getattr(p.plant, n)) / float(getattr(p.nominal, n)) for n in ("ix", "iy", "iz")]
    mass = float(p.plant.m) / float(p.nominal.m)
    plant = v.scale_inertia(*ratio)._replace(m=v.m * mass)
    return sc.replace(params=p._replace(plant=plant, nominal=v))


#: The references by name: the scenario's own, or hover where it starts (z = 1 m).
REFERENCES = ("scenario", "hover")


def with_reference(sc: Scenario, ref) -> Scenario:
    """``sc`` tracking ``ref``: ``"scenario"``, ``"hover"`` (at x = y = 0, z = 1 m, psi =
    0: where every scenario starts), a :class:`~quadjax.models.reference.WaypointParams`,
    or a pair ``(fn, params)`` of a function ``fn(t, params) -> (x, y, z, psi)``."""
    if isinstance(ref, str):
        if ref == "scenario":
            return sc
        if ref == "hover":
            return sc.replace(params=sc.params._replace(reference=reference.HoverParams()),
                              ref_fn=reference.hover, title=f"{sc.title}, tracking hover")  # fmt: skip
        fail("reference", ref, f"one of {', '.join(REFERENCES)}, a waypoint CSV (the CLI) or "
             "WaypointParams")  # fmt: skip
    if isinstance(ref, reference.WaypointParams):
        return sc.replace(params=sc.params._replace(reference=ref), ref_fn=reference.waypoints,
                          title=f"{sc.title}, tracking waypoints")  # fmt: skip
    if isinstance(ref, tuple) and len(ref) == 2 and callable(ref[0]):
        return sc.replace(params=sc.params._replace(reference=ref[1]), ref_fn=ref[0],
                          title=f"{sc.title}, tracking {getattr(ref[0], '__name__', 'a path')}")  # fmt: skip
    fail("reference", type(ref).__name__, f"one of {', '.join(REFERENCES)}, WaypointParams "
         "or a pair (fn, params)")  # fmt: skip


def scenario_at(number, duration, realism: str, gains=None, **config):
    """Scenario ``number`` at a realism level of :data:`REALISM` (noise and lag on unless
    ``off``), with ``gains`` (a mapping or pytree; default: the controller's)."""
    r = REALISM[realism]
    if r is None:
        return build(number, duration=duration, gains=gains, **config)
    params = build(number, **config).params._replace(realism=r)
    return build(number, duration=duration, gains=gains, params=params, sensor_noise=True,
                     rotor_lag=True, **config)  # fmt: skip
