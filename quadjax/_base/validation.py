"""Checks of user input, run in Python before anything is compiled: the primitives.

Every error is a :class:`ValidationError` (a ``ValueError``) whose message names the
field, the value and the accepted range, and whose ``field`` attribute is that name (the
CLI maps it onto its flag). This module imports nothing from quadjax; the checks of whole
parameter sets live in :mod:`quadjax.loop.checks`, those of :class:`~quadjax.params.SimConfig` in
its constructor.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import NoReturn

import numpy as np


class ValidationError(ValueError):
    """Bad user input: the message names the field, the value and the accepted range."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


def fail(field, value, accepted) -> NoReturn:
    raise ValidationError(f"{field} = {value!r} is invalid: expected {accepted}", field)


def check_positive(field, value):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        fail(field, value, "a positive number")
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        fail(field, value, "a positive number (> 0)")
    return arr


def check_range(field, value, lo, hi, lo_open=False, hi_open=True):
    try:
        v = float(value)
    except (TypeError, ValueError):
        fail(field, value, "a number")
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        fail(field, value, f"a number in {lb}{lo}, {hi}{rb}")
    return v


def check_count(field, value, most: int | None = None, why: str = ""):
    """A positive integer, at most ``most`` (``why``: what sets that bound) where given: every
    count a user gives has a bound the machine can meet."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        fail(field, value, "a positive integer (>= 1)" if most is None else
             f"an integer in [1, {most}]{why}")  # fmt: skip
    if most is not None and value > most:
        fail(field, value, f"an integer in [1, {most}]{why}")
    return int(value)


def check_keys(d, source: str, allowed, required=()):
    """``d`` a mapping whose keys are among ``allowed`` and include ``required``; else a
    :class:`ValidationError` naming ``source``, the first offending key and what is
    expected (the input files' shared check: gains, noise, battery, vehicle)."""
    from collections.abc import Mapping

    allowed = tuple(allowed)
    if not isinstance(d, Mapping):
        fail(source, type(d).__name__, f"a JSON object with {', '.join(allowed)}")
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ValidationError(f"{source}: unknown key {unknown[0]!r}: expected "
                              f"{', '.join(allowed)}", f"{source}.{unknown[0]}")  # fmt: skip
    missing = [k for k in required if k not in d]
    if missing:
        raise ValidationError(f"{source}: missing {', '.join(missing)}: expected all of "
                              f"{', '.join(required)}", f"{source}.{missing[0]}")  # fmt: skip
    return d


def check_seed(seed, field="seed"):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        fail(field, seed, f"an integer in [0, {2**31 - 1}]")
    return int(seed)


def check_choice(field, value, choices: type[enum.Enum]):
    """``value`` as a member of the string enum ``choices`` (it may be given as its value)."""
    try:
        return choices(value)
    except ValueError:
        fail(field, value, f"one of {', '.join(repr(c.value) for c in choices)}")


def check_bool(field, value):
    if not isinstance(value, (bool, np.bool_)):
        fail(field, value, "True or False")
    return bool(value)


def spec_field(default, help: str, *, flag: str | None = None, type=None, choices=None):
    """A field of a spec dataclass that carries its default and its help: the one source
    the command line builds its flags from (``quadjax.app.cli``). ``flag`` names the flag where
    it differs from the field (``--seeds`` for ``count``), ``type`` where the default is
    None, ``choices`` the accepted values."""
    meta = {"help": help, "flag": flag, "type": type, "choices": choices}
    return dataclasses.field(default=default, metadata=meta)


#: The draw options every batch job shares, one home for their defaults and help.
def inertia_spread_field():
    return spec_field(0.4, "inertia factors uniform in [1-F, 1+F]")


def mass_spread_field():
    return spec_field(0.0, "mass factor uniform in [1-F, 1+F]")


def seed_field(help: str = "base seed"):
    return spec_field(0, help, flag="--seed")


class Spec:
    """The base of the specs (frozen dataclasses of a job's settings, validated on
    construction): each check stores the value it accepted, through one method."""

    def _check(self, name: str, check, *args, field: str | None = None, **kwargs):
        """Field ``name`` as ``check(field, value, *args, **kwargs)`` accepts it (``field``,
        the name errors give, defaults to ``name``)."""
        value = check(field or name, getattr(self, name), *args, **kwargs)
        object.__setattr__(self, name, value)

    def _seed(self, name: str, field: str | None = None):
        """Field ``name`` checked as a seed (:func:`check_seed`)."""
        object.__setattr__(self, name, check_seed(getattr(self, name), field or name))
