"""Controllers behind one interface (:mod:`quadjax.models.controllers.base`), by name.

Adding one: its gains pytree (with the observer's ``k1, k2``), ``init``, ``step``, its
``loop_polynomial`` (or ``None``) in a :class:`Controller` record, and
``register(CONTROLLER)``, here for the built-in ones or in your own code; the closed loop,
sweeps, tuning and the CLI pick it up by name (``SimConfig.controller``, ``--controller``).
"""

from quadjax._base.validation import ValidationError, fail
from quadjax.models.controllers.base import ControlInputs, Controller, ControlOutputs

#: The registered controllers by name (filled by :func:`register`).
CONTROLLERS: dict[str, Controller] = {}


def register(controller: Controller, *, replace: bool = False) -> Controller:
    """Register ``controller`` under its name, after checking its record: the gains carry
    the observer's ``k1, k2``; ``positive``, ``nonnegative`` and ``tunable`` name gains; the
    loop polynomial is declared (a callable, or ``None`` for none). A name already taken is
    refused unless ``replace``."""
    if not isinstance(controller, Controller):
        fail("controller", controller, "a quadjax.models.controllers.Controller record")
    name = controller.name
    fields = getattr(controller.gains, "_fields", None)
    if fields is None:
        fail(f"controller {name}: gains", controller.gains, "a NamedTuple type of gain arrays")
    for obs in ("k1", "k2"):
        if obs not in fields:
            raise ValidationError(
                f"controller {name}: its gains must carry the observer's gains k1 and k2 "
                f"(defaults quadjax.params.OBSERVER_K1, OBSERVER_K2); they have "
                f"{', '.join(fields)}",
                "controller",
            )
    for group in ("positive", "nonnegative", "tunable"):
        for g in getattr(controller, group):
            if g not in fields:
                fail(f"controller {name}: {group}", g, f"gain names among {', '.join(fields)}")
    lp = controller.loop_polynomial
    if not (lp is None or callable(lp)):  # UNDECLARED, the default, is neither
        raise ValidationError(
            f"controller {name}: declare loop_polynomial, f(gains) -> (a1, a0) of the loop's "
            "error polynomial s^2 + a1 s + a0 per channel, or None if it has none",
            "controller",
        )
    if name in CONTROLLERS and not replace and CONTROLLERS[name] is not controller:
        fail("controller", name, f"a name not yet registered ({', '.join(CONTROLLERS)})")
    CONTROLLERS[name] = controller
    return controller


def get_controller(name: str) -> Controller:
    """The controller called ``name``; a :class:`~quadjax._base.validation.ValidationError`
    listing the valid names otherwise."""
    if name not in CONTROLLERS:
        fail("controller", name, f"one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


def controller_of(gains) -> Controller:
    """The registered controller whose gains type is ``type(gains)``."""
    for c in CONTROLLERS.values():
        if type(gains) is c.gains:
            return c
    fail("gains", type(gains).__name__, "the gains of a registered controller")


from quadjax.models.controllers import afbc, backstepping, geometric, pid  # noqa: E402

for _c in (afbc.CONTROLLER, backstepping.CONTROLLER, pid.CONTROLLER, geometric.CONTROLLER):
    register(_c)

__all__ = [
    "CONTROLLERS", "ControlInputs", "ControlOutputs", "Controller", "controller_of",
    "get_controller", "register",
]  # fmt: skip
