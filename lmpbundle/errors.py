"""Exceptions raised by lmpbundle, and the checks that raise :class:`InputError`."""

from numbers import Integral, Real

import numpy as np


class InputError(ValueError):
    """Bad user input: the message names the field, the value and the allowed range."""


class LammpsError(RuntimeError):
    """LAMMPS failed, or its log lacks what a record needs; the message quotes the end of its log."""


def require(condition: object, field: str, value, allowed: str) -> None:
    """Raise :class:`InputError` unless ``condition`` holds (is truthy)."""
    if not condition:
        raise InputError(f"{field} = {value!r} is invalid: allowed {allowed}")


def number(field_name: str, v, allowed: str, ok) -> float:
    """``v`` as a float if it is a finite number (not a bool) with ``ok(v)``, else InputError."""
    is_num = isinstance(v, Real) and not isinstance(v, bool)
    require(is_num and np.isfinite(v) and ok(float(v)), field_name, v, allowed)
    return float(v)


def integer(field_name: str, v, allowed: str, ok) -> int:
    """``v`` as an int if it is an integer (not a bool) with ``ok(v)``, else InputError."""
    require(isinstance(v, Integral) and not isinstance(v, bool) and ok(v), field_name, v, allowed)
    return int(v)
