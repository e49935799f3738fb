"""The controller interface of the closed loop (docs/architecture.md).

A controller is a :class:`Controller`: a name, a gains pytree type (whose default instance is
the controller's default gains), ``init(dtype, batch_shape) -> state`` and one step of the loop's common
shape, ``step(state, ControlInputs, params, config) -> (state, ControlOutputs)``, where
``params`` is the whole :class:`~quadjax.params.Params` (the gains are ``params.gains``) and
``config`` the :class:`~quadjax.params.SimConfig`. Every controller reads the same high-gain
observer's estimates (velocities are not measured) and the same references, and its
commands go through the same mixing and rotor saturation. Every gains pytree carries the
observer's gains ``k1, k2`` (the observer is shared, its gains are tuned with the rest;
defaults :data:`~quadjax.params.OBSERVER_K1`, :data:`~quadjax.params.OBSERVER_K2`), and
:func:`quadjax.models.controllers.register` checks it.

Every controller declares its ``loop_polynomial``: ``f(gains) -> (a1, a0)``, per channel, the
coefficients of the error polynomial :math:`s^2 + a_1 s + a_0` of the loop the observer
feeds, which the tuner keeps slower than the observer (:mod:`quadjax.analysis.tuning.ordering`); or
``None``, declaring that it has none (no ordering penalty).

Layout (:mod:`quadjax._base.layout`): every array is components first, batch last; the shapes
below are written for one flight, and a batch appends its axes (``(6, *batch)``). The gains
arrive lifted (a shared ``(6,)`` gain as ``(6, 1)`` for a batch of rank 1), so they
broadcast against the states.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax


class ControlInputs(NamedTuple):
    """What a controller sees at t_k. Subsystem order (phi, theta, psi, z, x, y)."""

    x1hat: jax.Array  # (6, *batch) observer's pose estimate
    x2hat: jax.Array  # (6,) observer's pose-rate estimate
    pos_d: jax.Array  # (3,) desired (z, x, y) [m]
    pos_d_dot: jax.Array  # (3,) its rate [m/s]
    pos_d_ddot: jax.Array  # (3,) its acceleration [m/s^2]
    psi_d: jax.Array  # () desired yaw [rad]
    psi_d_dot: jax.Array  # () its rate [rad/s]
    psi_d_ddot: jax.Array  # () its acceleration [rad/s^2]
    first_step: jax.Array  # () bool, t = 0


class ControlOutputs(NamedTuple):
    u: jax.Array  # (4,) commanded (u1, u2, u3, u4) [N, N, N, N] before mixing and saturation
    u_xy: jax.Array  # (2,) commanded x, y accelerations (u5, u6): the observer's x, y input
    att_d: jax.Array  # (3,) desired (phi, theta, psi) [rad] (phi_d, theta_d before filtering)


#: The default of ``Controller.loop_polynomial``: not declared, which ``register`` refuses.
UNDECLARED = "undeclared"


class Controller(NamedTuple):
    name: str
    gains: type  # NamedTuple of arrays; gains() are the defaults
    init: Callable  # init(dtype, batch_shape) -> state pytree
    step: Callable  # step(state, ControlInputs, params, config) -> (state, ControlOutputs)
    positive: tuple = ()  # gains that must be > 0
    nonnegative: tuple = ()  # gains that must be >= 0
    tunable: tuple = ()  # the gains `quadjax tune` tunes by default
    doc: str = ""  # one line for --help and errors
    # f(gains) -> (a1, a0) of the loop's error polynomial per channel, or None: no such loop
    loop_polynomial: Callable | None | str = UNDECLARED
