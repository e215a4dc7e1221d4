"""Checks of constructor arguments: fail at construction, naming the argument, its value and the valid range."""

from __future__ import annotations

import math
import numbers
from typing import Any


def as_int(name: str, value: Any, minimum: int = 1) -> int:
    """
    An integer argument ``>= minimum``; integral floats (as YAML and rl_zoo3's ``-params`` give them) are accepted.

    :param name: the argument's name, for the error message
    :param value: the value given
    :param minimum: the smallest valid value
    :return: the value as an ``int``
    """
    integral = isinstance(value, numbers.Integral) or (isinstance(value, numbers.Real) and float(value).is_integer())
    if isinstance(value, bool) or not integral or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def as_float(
    name: str, value: Any, low: float = -math.inf, high: float = math.inf, low_open: bool = False, high_open: bool = False
) -> float:
    """
    A finite real argument in the interval from ``low`` to ``high`` (each end closed unless said open).

    :param name: the argument's name, for the error message
    :param value: the value given
    :param low: lower bound
    :param high: upper bound
    :param low_open: exclude ``low``
    :param high_open: exclude ``high``
    :return: the value as a ``float``
    """
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number in {interval}, got {value!r}")
    value = float(value)
    if value < low or value > high or (low_open and value == low) or (high_open and value == high):
        raise ValueError(f"{name} must be in {interval}, got {value!r}")
    return value


def check_numbers(
    arguments: dict[str, Any],
    integers: dict[str, int],
    reals: dict[str, tuple[float, float, bool, bool]],
) -> dict[str, Any]:
    """
    Check named numeric arguments with :func:`as_int` and :func:`as_float`.

    :param arguments: the values, by name (e.g. a constructor's ``locals()``)
    :param integers: integer arguments and their minimum
    :param reals: real arguments and their interval ``(low, high, low_open, high_open)``
    :return: the checked values, by name
    """
    checked: dict[str, Any] = {name: as_int(name, arguments[name], low) for name, low in integers.items()}
    checked.update({name: as_float(name, arguments[name], *interval) for name, interval in reals.items()})
    return checked
