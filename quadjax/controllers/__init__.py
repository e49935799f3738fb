"""Controllers behind one interface (:mod:`quadjax.controllers.base`), by name.

Adding one: a module here with its gains pytree, ``init``, ``step`` and a ``CONTROLLER``
record, and an entry in :data:`CONTROLLERS`; the closed loop, sweeps, tuning and the CLI
pick it up by name (``SimConfig.controller``, ``--controller``).
"""

from quadjax.controllers import afbc, backstepping, geometric, pid
from quadjax.controllers.base import ControlInputs, Controller, ControlOutputs
from quadjax.validation import fail

CONTROLLERS: dict[str, Controller] = {
    c.name: c
    for c in (afbc.CONTROLLER, backstepping.CONTROLLER, pid.CONTROLLER, geometric.CONTROLLER)
}


def get_controller(name: str) -> Controller:
    """The controller called ``name``; a :class:`~quadjax.validation.ValidationError`
    listing the valid names otherwise."""
    if name not in CONTROLLERS:
        fail("controller", name, f"one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


__all__ = ["CONTROLLERS", "ControlInputs", "ControlOutputs", "Controller", "get_controller"]
