"""The paper's scenarios (Sec. 5, docs/modelling.md §6) as named configurations.

1. Circle, no disturbance, 60 s.
2. Scenario 1 under the Dryden gust.
3. Spiral, 40 s, plant inertia (Ix, Iy, Iz) +40 %; controller and observer keep the nominal
   model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from quadjax import reference
from quadjax.params import Params, PhysParams, SimConfig
from quadjax.validation import fail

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
