"""Direct tests of the shared argument validators in cumuliform.validation."""

from __future__ import annotations

import math
import re
from fractions import Fraction

import numpy as np
import pytest

from cumuliform.validation import as_int, as_real, as_seed, check, is_finite_real

BOOLS = [True, False, np.True_, np.False_]


# --- check ----------------------------------------------------------------------------------------------------


def test_check_passes_silently_when_ok() -> None:
    check(True, "demo", "width", 3, "> 0")
    check(np.True_, "demo", "width", 3, "> 0")  # type: ignore[arg-type]
    check(np.float64(1.0) > 0, "demo", "width", 3, "> 0")  # type: ignore[arg-type]


def test_check_message_names_kind_field_value_and_expectation() -> None:
    with pytest.raises(ValueError) as info:
        check(False, "demo", "width", -2.5, "> 0 metres")
    assert str(info.value) == "demo parameter width = -2.5 is invalid: expected > 0 metres"


def test_check_raises_on_any_falsy_condition() -> None:
    for falsy in (np.False_, np.float64(1.0) < 0, 0):
        with pytest.raises(ValueError, match="width"):
            check(falsy, "demo", "width", 3, "> 0")  # type: ignore[arg-type]


def test_check_shows_the_value_as_repr() -> None:
    with pytest.raises(ValueError, match=re.escape("name = 'x' is invalid")):
        check(False, "demo", "name", "x", "one of ('a', 'b')")


# --- is_finite_real -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [0, -3, 2.5, -0.0, np.float32(1.5), np.float64(-2.0), np.int64(7), np.uint8(4),
                                   Fraction(1, 3), 1e308])
def test_is_finite_real_accepts_finite_numbers(value: object) -> None:
    assert is_finite_real(value)


@pytest.mark.parametrize("value", [*BOOLS, math.nan, math.inf, -math.inf, np.float32("nan"), np.float64("inf"),
                                   10**400, -(10**400), "1", None, 1j, [1.0], np.array([1.0])])
def test_is_finite_real_rejects_bools_non_finite_and_non_numbers(value: object) -> None:
    assert not is_finite_real(value)


# --- as_int ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [0, 5, -5, np.int64(5), np.int32(-5), np.uint8(5), np.array(5), 2**70])
def test_as_int_accepts_ints_and_numpy_ints_and_returns_plain_int(value: object) -> None:
    result = as_int("count", value)
    assert type(result) is int and result == int(value)  # type: ignore[call-overload]


@pytest.mark.parametrize("value", [*BOOLS, 1.0, 1.5, np.float64(2.0), "3", None, Fraction(2, 1), [1]])
def test_as_int_rejects_bools_floats_and_non_numbers(value: object) -> None:
    with pytest.raises(ValueError) as info:
        as_int("count", value)
    assert str(info.value) == f"count must be an int, got {value!r}"


def test_as_int_bounds_are_inclusive() -> None:
    assert as_int("count", 2, 2, 4) == 2
    assert as_int("count", 4, 2, 4) == 4
    for outside in (1, 5):
        with pytest.raises(ValueError) as info:
            as_int("count", outside, 2, 4)
        assert str(info.value) == f"count must be an int in [2, 4], got {outside}"


def test_as_int_open_bounds() -> None:
    assert as_int("count", -(10**9)) == -(10**9)
    assert as_int("count", 10**9, 0) == 10**9
    assert as_int("count", -(10**9), None, 0) == -(10**9)
    with pytest.raises(ValueError, match=re.escape("count must be an int >= 0, got -1")):
        as_int("count", -1, 0)
    with pytest.raises(ValueError, match=re.escape("count must be an int <= 0, got 1")):
        as_int("count", 1, None, 0)


def test_as_int_reports_a_numpy_int_as_the_converted_value() -> None:
    with pytest.raises(ValueError, match=re.escape("step must be an int in [0, 10], got 11")):
        as_int("step", np.int16(11), 0, 10)


# --- as_real --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [0, 3, 2.5, np.float32(1.5), np.int64(2), np.uint8(1), Fraction(5, 2)])
def test_as_real_accepts_real_numbers_and_returns_plain_float(value: object) -> None:
    result = as_real("beta", value, 0.0, 5.0)
    assert type(result) is float and result == float(value)  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [*BOOLS, "1.0", None, 1j, [1.0]])
def test_as_real_rejects_bools_and_non_numbers(value: object) -> None:
    with pytest.raises(ValueError) as info:
        as_real("beta", value, 0.0, 5.0)
    assert str(info.value) == f"beta must be a real number, got {value!r}"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float64("nan"), 10**400])
def test_as_real_rejects_non_finite_even_with_infinite_bounds(value: object) -> None:
    with pytest.raises(ValueError, match=r"^beta must be a finite number in \[-inf, inf\], got "):
        as_real("beta", value, -math.inf, math.inf)


def test_as_real_bounds_are_inclusive() -> None:
    assert as_real("beta", 0.0, 0.0, 5.0) == 0.0
    assert as_real("beta", 5, 0.0, 5.0) == 5.0
    for outside in (-1e-12, 5.000001):
        with pytest.raises(ValueError) as info:
            as_real("beta", outside, 0.0, 5.0)
        assert str(info.value) == f"beta must be a finite number in [0.0, 5.0], got {outside!r}"


# --- as_seed --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [0, 1, 2**64, np.int64(3), np.uint8(4)])
def test_as_seed_accepts_non_negative_ints(value: object) -> None:
    for allow_sequence in (False, True):
        result = as_seed(value, allow_sequence)
        assert type(result) is int and result == int(value)  # type: ignore[call-overload]


@pytest.mark.parametrize("value", [*BOOLS, -1, np.int8(-1), 1.0, 1.5, "0", None])
def test_as_seed_rejects_bools_negatives_and_non_ints(value: object) -> None:
    with pytest.raises(ValueError, match=r"^seed must be a non-negative int, got "):
        as_seed(value)
    with pytest.raises(ValueError, match=r"^seed must be a non-negative int or a numpy SeedSequence, got "):
        as_seed(value, allow_sequence=True)


def test_as_seed_message_shows_the_value() -> None:
    with pytest.raises(ValueError, match=re.escape("seed must be a non-negative int, got -7")):
        as_seed(-7)
    with pytest.raises(ValueError, match=re.escape("got '3'")):
        as_seed("3")


def test_as_seed_passes_a_seed_sequence_only_when_allowed() -> None:
    sequence = np.random.SeedSequence(5)
    assert as_seed(sequence, allow_sequence=True) is sequence
    with pytest.raises(ValueError, match="seed must be a non-negative int, got SeedSequence"):
        as_seed(sequence)
    with pytest.raises(ValueError, match="seed"):
        as_seed(np.random.default_rng(5), allow_sequence=True)
