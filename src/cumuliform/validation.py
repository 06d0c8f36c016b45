"""Argument validation shared by the modules: one place for the rules and the wording of the errors.

Rules, the same everywhere:

* bools (``True``, ``numpy.True_``) are never numbers here, although Python counts them as ints;
* an int is anything ``operator.index`` accepts (``int``, ``numpy.int64``, ``numpy.uint8``, ...), never a float,
  even a whole one (``8.0``);
* a real is a finite ``numbers.Real`` (``int``, ``float``, ``numpy.float32``, ``Fraction``, ...): NaN, +-inf and
  ints too large for a float are rejected;
* bounds are inclusive; ``None`` leaves a side of an int range open.

Every failure is a ``ValueError``. Two wordings, by what is checked:

* fields of a parameter set (``check``, and every declared table, see ``cumuliform.declare``): a
  ``ParameterError`` carrying ``table``, ``key``, ``value`` and ``expected``, worded
  ``"{table} parameter {key} = {value!r} is invalid: expected {expected}"``;
* function arguments (``as_int``, ``as_real``, ``as_seed``): ``"{name} must be {expected}, got {value!r}"``,
  where the value is shown as converted (``operator.index``, ``float``) once it is known to be a number.
"""

from __future__ import annotations

import math
import numbers
import operator
from typing import Literal, overload

import numpy as np

__all__ = ["ParameterError", "check", "is_finite_real", "as_index", "as_float", "as_int", "as_real", "as_seed"]


class ParameterError(ValueError):
    """A bad value of one key of a parameter table, as data: callers (the scene reader) format it themselves.

    ``others``: further problems found in the same check, first to last (a table reports every bad key at once).
    """

    def __init__(self, table: str, key: str, value: object, expected: str,
                 others: tuple[ParameterError, ...] = ()) -> None:
        self.table = table
        self.key = key
        self.value = value
        self.expected = expected
        self.others = others
        super().__init__(f"{table} parameter {key} = {value!r} is invalid: expected {expected}")

    def __reduce__(self) -> tuple:  # pickles whole (e.g. back from a Dask worker)
        return type(self), (self.table, self.key, self.value, self.expected, self.others)


def check(ok: bool, kind: str, name: str, value: object, expected: str) -> None:
    """Raise ``ParameterError(kind, name, value, expected)`` unless ``ok``."""
    if not ok:
        raise ParameterError(kind, name, value, expected)


def as_index(value: object) -> int | None:
    """``operator.index(value)``, or None for a bool or anything that is not an int."""
    if isinstance(value, (bool, np.bool_)):
        return None
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        return None


def as_float(value: object) -> float | None:
    """``float(value)`` for a real number that is not a bool (+-inf for an int beyond float range), else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return None
    try:
        return float(value)
    except OverflowError:  # an int or Fraction beyond float range
        return math.inf if value > 0 else -math.inf  # type: ignore[operator]  # numbers.Real has no typed ">"


def is_finite_real(value: object) -> bool:
    """Whether ``value`` is a real number (not a bool) with a finite float value."""
    number = as_float(value)
    return number is not None and math.isfinite(number)


def as_int(name: str, value: object, low: int | None = None, high: int | None = None) -> int:
    """``value`` as a plain int in ``[low, high]`` (inclusive; None: unbounded), else ValueError naming ``name``.

    Messages: ``"{name} must be an int, got {value!r}"``, then ``"{name} must be an int >= {low}"`` (or
    ``<= {high}``, or ``in [{low}, {high}]``) ``", got {operator.index(value)!r}"``.
    """
    number = as_index(value)
    if number is None:
        raise ValueError(f"{name} must be an int, got {value!r}")
    if (low is not None and number < low) or (high is not None and number > high):
        if high is None:
            allowed = f">= {low}"
        elif low is None:
            allowed = f"<= {high}"
        else:
            allowed = f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an int {allowed}, got {number!r}")
    return number


def as_real(name: str, value: object, low: float, high: float) -> float:
    """``value`` as a finite float in ``[low, high]`` (inclusive), else ValueError naming ``name``.

    Messages: ``"{name} must be a real number, got {value!r}"`` for a non-number or a bool, and
    ``"{name} must be a finite number in [{low}, {high}], got {float(value)!r}"`` otherwise.
    """
    number = as_float(value)
    if number is None:
        raise ValueError(f"{name} must be a real number, got {value!r}")
    if not (math.isfinite(number) and low <= number <= high):
        raise ValueError(f"{name} must be a finite number in [{low}, {high}], got {number!r}")
    return number


@overload
def as_seed(value: object, allow_sequence: Literal[False] = False) -> int: ...


@overload
def as_seed(value: object, allow_sequence: bool) -> int | np.random.SeedSequence: ...


def as_seed(value: object, allow_sequence: bool = False) -> int | np.random.SeedSequence:
    """A seed for ``numpy.random.default_rng``: a non-negative int (returned as a plain int) or, with
    ``allow_sequence``, a ``numpy.random.SeedSequence`` (returned as is); else ValueError
    ``"seed must be a non-negative int[ or a numpy SeedSequence], got ..."`` (a negative int shown converted)."""
    if allow_sequence and isinstance(value, np.random.SeedSequence):
        return value
    number = as_index(value)
    if number is None or number < 0:
        expected = "a non-negative int or a numpy SeedSequence" if allow_sequence else "a non-negative int"
        shown = value if number is None else number
        raise ValueError(f"seed must be {expected}, got {shown!r}")
    return number
