"""hnr_taichi.checks: the scalar argument checks name the argument and what was expected."""

import math
import re
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hnr_taichi import checks

# --------------------------------------------------------------------------------- integer


@given(st.integers(), st.sampled_from([int, np.int8, np.int32, np.int64, np.uint16]))
def test_integer_returns_a_python_int_of_any_integral_type(value, kind):
    info = np.iinfo(kind) if kind is not int else None
    if info is not None:
        value = min(max(value, info.min), info.max)
    out = checks.integer("n", kind(value))
    assert type(out) is int and out == value


@pytest.mark.parametrize("value", [True, False, np.bool_(True)])
def test_integer_refuses_bools(value):
    with pytest.raises(TypeError, match=r"^n: expected an int, got (bool|bool_)$"):
        checks.integer("n", value)


@pytest.mark.parametrize("value", [1.0, 2.5, "3", None, Fraction(1, 1), np.float64(1.0)])
def test_integer_refuses_other_types(value):
    with pytest.raises(TypeError, match=rf"^n: expected an int, got {type(value).__name__}$"):
        checks.integer("n", value)


def test_integer_wrong_type_can_be_a_value_error_showing_the_value():
    with pytest.raises(ValueError, match=r"^workers: expected an int >= 1, got True$"):
        checks.integer("workers", True, minimum=1, wrong_type=ValueError)
    with pytest.raises(ValueError, match=r"^seed: expected an int, got '3'$"):
        checks.integer("seed", "3", wrong_type=ValueError)


@given(st.integers(-50, 50), st.integers(-50, 50), st.integers(-50, 50))
def test_integer_bounds_are_inclusive(lo, hi, value):
    inside = lo <= value <= hi
    if inside:
        assert checks.integer("k", value, minimum=lo, maximum=hi) == value
    else:
        with pytest.raises(ValueError, match=rf"^k: expected an int from {lo} to {hi}, "):
            checks.integer("k", value, minimum=lo, maximum=hi)


@pytest.mark.parametrize(
    ("kwargs", "value", "message"),
    [
        ({"minimum": 1}, 0, "workers: expected an int >= 1, got 0"),
        ({"maximum": 64}, 65, "workers: expected an int <= 64, got 65"),
        ({"minimum": 2, "maximum": 8}, 9, "workers: expected an int from 2 to 8, got 9"),
        ({"minimum": 0}, np.int64(-3), "workers: expected an int >= 0, got -3"),
        (
            {"minimum": 8, "what": "a side >= 8 (pixels)"},
            4,
            "workers: expected a side >= 8 (pixels), got 4",
        ),
    ],
)
def test_integer_messages(kwargs, value, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        checks.integer("workers", value, **kwargs)


# --------------------------------------------------------------------------------- number


@given(st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(10**6), 10**6))
def test_number_accepts_finite_reals_and_returns_a_float(value):
    out = checks.number("x", value)
    assert type(out) is float and out == float(value)


@pytest.mark.parametrize("value", [np.float32(0.5), np.float64(0.5), np.int64(3), Fraction(1, 2)])
def test_number_accepts_numpy_and_other_reals(value):
    assert checks.number("x", value) == float(value)


@pytest.mark.parametrize("value", [True, False, "1.0", None, 1j, [1.0]])
def test_number_refuses_bools_and_non_reals(value):
    with pytest.raises(TypeError, match=r"^x: expected a finite number, got \w+$"):
        checks.number("x", value)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float32("nan")])
def test_number_refuses_nan_and_inf_by_default(value):
    with pytest.raises(ValueError, match=r"^x: expected a finite number, got "):
        checks.number("x", value)


def test_number_finite_false_lets_infinities_through_but_not_nan_under_a_bound():
    assert checks.number("x", math.inf, finite=False) == math.inf
    assert math.isnan(checks.number("x", math.nan, finite=False))  # no bound: anything real
    assert checks.number("x", math.inf, above=0, finite=False) == math.inf
    with pytest.raises(ValueError, match=r"^x: expected a number > 0, got nan$"):
        checks.number("x", math.nan, above=0, finite=False)
    with pytest.raises(ValueError, match=r"^x: expected a number >= 0, got -inf$"):
        checks.number("x", -math.inf, minimum=0, finite=False)


@given(st.floats(-3, 3), st.booleans(), st.booleans())
def test_number_bounds_inclusive_and_exclusive(value, lo_open, hi_open):
    lo = {"above": -1.0} if lo_open else {"minimum": -1.0}
    hi = {"below": 1.0} if hi_open else {"maximum": 1.0}
    ok_lo = value > -1.0 if lo_open else value >= -1.0
    ok_hi = value < 1.0 if hi_open else value <= 1.0
    interval = ("(" if lo_open else "[") + "-1.0, 1.0" + (")" if hi_open else "]")
    if ok_lo and ok_hi:
        assert checks.number("d", value, **lo, **hi) == value
    else:
        with pytest.raises(
            ValueError, match=rf"^d: expected a finite number in {re.escape(interval)}"
        ):
            checks.number("d", value, **lo, **hi)


@pytest.mark.parametrize(
    ("kwargs", "value", "message"),
    [
        ({"above": 0}, 0.0, "lr: expected a finite number > 0, got 0.0"),
        ({"minimum": 0}, -1, "lr: expected a finite number >= 0, got -1"),
        ({"maximum": 180}, 181.0, "lr: expected a finite number <= 180, got 181.0"),
        ({"below": 1}, 1.0, "lr: expected a finite number < 1, got 1.0"),
        ({"minimum": 0, "below": 1}, 1.0, "lr: expected a finite number in [0, 1), got 1.0"),
        ({"above": 0, "what": "a radius > 0 (m)"}, -2.0, "lr: expected a radius > 0 (m), got -2.0"),
    ],
)
def test_number_messages(kwargs, value, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        checks.number("lr", value, **kwargs)


def test_number_wrong_type_can_be_a_value_error():
    with pytest.raises(ValueError, match=r"^d: expected a finite number >= 0, got True$"):
        checks.number("d", True, minimum=0, wrong_type=ValueError)


def test_number_refuses_two_lower_or_two_upper_bounds():
    with pytest.raises(ValueError, match="minimum and above"):
        checks.number("x", 1.0, minimum=0, above=0)
    with pytest.raises(ValueError, match="maximum and below"):
        checks.number("x", 1.0, maximum=2, below=2)


# ------------------------------------------------------------------- one_of, flag, text


def test_one_of():
    assert checks.one_of("precision", "bf16", ("fp32", "bf16")) == "bf16"
    assert checks.one_of("schema", "hnr", {"hnr": 1, "clip": 2}) == "hnr"  # a dict's keys
    with pytest.raises(
        ValueError, match=r"^precision: expected one of \('fp32', 'bf16'\), got 'fp16'$"
    ):
        checks.one_of("precision", "fp16", ["fp32", "bf16"])


@pytest.mark.parametrize("value", [True, False])
def test_flag_accepts_bools(value):
    assert checks.flag("render", value) is value


@pytest.mark.parametrize("value", [0, 1, np.bool_(True), "yes", None])
def test_flag_refuses_other_values(value):
    with pytest.raises(TypeError, match=r"^render: expected a bool, got \w+$"):
        checks.flag("render", value)
    with pytest.raises(
        ValueError, match=rf"^render: expected a bool, got {re.escape(repr(value))}$"
    ):
        checks.flag("render", value, wrong_type=ValueError)


def test_text():
    assert checks.text("clip", "synthetic") == "synthetic"
    assert checks.text("clip", " ") == " "  # whitespace is text unless strip=True
    assert checks.text("note", "", empty=True) == ""
    with pytest.raises(ValueError, match=r"^clip: expected a non-empty str, got ''$"):
        checks.text("clip", "")
    with pytest.raises(ValueError, match=r"^clip: expected a CLIP spec, got ' '$"):
        checks.text("clip", " ", strip=True, what="a CLIP spec")
    with pytest.raises(TypeError, match=r"^clip: expected a non-empty str, got int$"):
        checks.text("clip", 3)
    with pytest.raises(TypeError, match=r"^note: expected a str, got NoneType$"):
        checks.text("note", None, empty=True)
    with pytest.raises(ValueError, match=r"^clip: expected a non-empty str, got None$"):
        checks.text("clip", None, wrong_type=ValueError)


# ------------------------------------------------------------------ the ops' spellings


@pytest.mark.parametrize(
    ("call", "exc", "message"),
    [
        (
            lambda: checks.positive_int("k", 0, maximum=64),
            ValueError,
            "k: expected an int >= 1, got 0",
        ),
        (
            lambda: checks.positive_int("k", 65, maximum=64),
            ValueError,
            "k: expected an int <= 64, got 65",
        ),
        (lambda: checks.positive_int("k", 2.5), TypeError, "k: expected an int >= 1, got float"),
        (lambda: checks.nonnegative_int("n", -1), ValueError, "n: expected an int >= 0, got -1"),
        (
            lambda: checks.nonnegative_int("n", 9, maximum=8),
            ValueError,
            "n: expected an int <= 8, got 9",
        ),
        (
            lambda: checks.positive_float("r", 0.0),
            ValueError,
            "r: expected a positive finite number, got 0.0",
        ),
        (
            lambda: checks.positive_float("r", "1"),
            TypeError,
            "r: expected a positive finite number, got str",
        ),
        (
            lambda: checks.finite_float("f", math.nan),
            ValueError,
            "f: expected a finite number, got nan",
        ),
        (
            lambda: checks.finite_float("f", None),
            TypeError,
            "f: expected a finite number, got NoneType",
        ),
    ],
)
def test_ops_spellings_keep_their_messages(call, exc, message):
    with pytest.raises(exc, match=f"^{re.escape(message)}$"):
        call()


def test_ops_spellings_return_python_scalars():
    assert type(checks.positive_int("k", np.int32(4), maximum=64)) is int
    assert type(checks.nonnegative_int("n", np.uint8(0))) is int
    assert type(checks.positive_float("r", np.float32(0.5))) is float
    assert type(checks.finite_float("f", 3)) is float


def test_ops_checks_are_the_shared_ones():
    from hnr_taichi.ops import _checks

    for name in ("positive_int", "nonnegative_int", "positive_float", "finite_float"):
        assert getattr(_checks, name) is getattr(checks, name)


def test_divisor_names_both_arguments():
    assert checks.divisor("n_heads", 4, "hidden_size", 128) == 4
    with pytest.raises(
        ValueError, match=r"n_heads: expected a divisor of hidden_size = 128, got 3"
    ):
        checks.divisor("n_heads", 3, "hidden_size", 128)
