"""Checks of scalar arguments, shared by the configs and functions of the package.

Each helper returns the value (an ``int``, ``float``, ``bool`` or ``str``) when it is fine and
otherwise raises an error that names the argument and what was expected, in the project's
form ``"<name>: expected <what>, got <value>"``::

    >>> integer("workers", 0, minimum=1)
    Traceback (most recent call last):
    ...
    ValueError: workers: expected an int >= 1, got 0

A value out of range raises ``ValueError`` and is shown by its repr. A value of the wrong type
raises ``wrong_type`` (``TypeError`` unless the caller asks for another, as the configs do that
report every bad field as a ``ValueError``); it is shown by its type's name when the error is
a ``TypeError`` and by its repr otherwise. ``what`` replaces the generated description where a
call site says more (a unit, a reason, that ``None`` is also allowed).

``bool`` is never an int or a number here, although Python treats it as one.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any, TypeVar

__all__ = [
    "divisor",
    "finite_float",
    "flag",
    "integer",
    "nonnegative_int",
    "number",
    "one_of",
    "positive_float",
    "positive_int",
    "text",
]

T = TypeVar("T")


def _wrong_type(name: str, what: str, value: object, error: type[Exception]) -> Exception:
    got = type(value).__name__ if issubclass(error, TypeError) else repr(value)
    return error(f"{name}: expected {what}, got {got}")


def integer(
    name: str,
    value: Any,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    what: str | None = None,
    wrong_type: type[Exception] = TypeError,
) -> int:
    """``value`` as an ``int``: an int or numpy integer (not a bool) within the bounds.

    Both bounds are inclusive. The description is ``"an int"``, ``"an int >= minimum"``,
    ``"an int <= maximum"`` or ``"an int from minimum to maximum"`` unless ``what`` is given.
    """
    if what is None:
        if minimum is not None and maximum is not None:
            what = f"an int from {minimum} to {maximum}"
        elif minimum is not None:
            what = f"an int >= {minimum}"
        elif maximum is not None:
            what = f"an int <= {maximum}"
        else:
            what = "an int"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _wrong_type(name, what, value, wrong_type)
    v = int(value)
    if (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
        raise ValueError(f"{name}: expected {what}, got {v!r}")
    return v


def _interval(
    minimum: float | None, maximum: float | None, above: float | None, below: float | None
) -> str:
    lo = f">= {minimum}" if minimum is not None else f"> {above}" if above is not None else ""
    hi = f"<= {maximum}" if maximum is not None else f"< {below}" if below is not None else ""
    if lo and hi:
        left = f"[{minimum}" if minimum is not None else f"({above}"
        right = f"{maximum}]" if maximum is not None else f"{below})"
        return f" in {left}, {right}"
    return f" {lo or hi}" if lo or hi else ""


def number(
    name: str,
    value: Any,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    above: float | None = None,
    below: float | None = None,
    finite: bool = True,
    what: str | None = None,
    wrong_type: type[Exception] = TypeError,
) -> float:
    """``value`` as a ``float``: a real number (not a bool) within the bounds.

    ``minimum`` and ``maximum`` are inclusive bounds, ``above`` and ``below`` exclusive ones
    (give at most one of each pair). NaN is refused whenever it is refused by ``finite`` or by
    a bound; ``finite=False`` lets infinities through the bounds they satisfy. The description
    is ``"a finite number"`` (``"a number"`` with ``finite=False``) followed by the bounds,
    ``"> 0"`` or ``"in [0, 1)"``, unless ``what`` is given.
    """
    if minimum is not None and above is not None:
        raise ValueError(f"{name}: give at most one of minimum and above")
    if maximum is not None and below is not None:
        raise ValueError(f"{name}: give at most one of maximum and below")
    if what is None:
        what = ("a finite number" if finite else "a number") + _interval(
            minimum, maximum, above, below
        )
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _wrong_type(name, what, value, wrong_type)
    v = float(value)
    ok = (
        (not finite or math.isfinite(v))
        and (minimum is None or v >= minimum)
        and (above is None or v > above)
        and (maximum is None or v <= maximum)
        and (below is None or v < below)
    )
    if not ok:
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    return v


def one_of(name: str, value: T, choices: Iterable[Any]) -> T:
    """``value`` when it is one of ``choices`` (a tuple, list, set or the keys of a dict).

    ``ValueError`` otherwise, listing the choices.
    """
    options = tuple(choices)
    if value not in options:
        raise ValueError(f"{name}: expected one of {options}, got {value!r}")
    return value


def flag(name: str, value: Any, *, wrong_type: type[Exception] = TypeError) -> bool:
    """``value`` when it is a ``bool`` (``True`` or ``False``, not 0 or 1)."""
    if not isinstance(value, bool):
        raise _wrong_type(name, "a bool", value, wrong_type)
    return value


def text(
    name: str,
    value: Any,
    *,
    empty: bool = False,
    strip: bool = False,
    what: str | None = None,
    wrong_type: type[Exception] = TypeError,
) -> str:
    """``value`` when it is a ``str``, non-empty unless ``empty`` is true.

    With ``strip`` a string of only whitespace counts as empty. The description is
    ``"a non-empty str"`` (``"a str"`` with ``empty=True``) unless ``what`` is given; an
    empty string raises ``ValueError``.
    """
    if what is None:
        what = "a str" if empty else "a non-empty str"
    if not isinstance(value, str):
        raise _wrong_type(name, what, value, wrong_type)
    if not empty and not (value.strip() if strip else value):
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    return value


# The spellings of the ops (hnr_taichi.ops): each bound is reported on its own.


def positive_float(name: str, value: Any) -> float:
    """A finite number > 0, as a ``float``."""
    return number(name, value, above=0.0, what="a positive finite number")


def finite_float(name: str, value: Any) -> float:
    """A finite number, as a ``float``."""
    return number(name, value)


def positive_int(name: str, value: Any, *, maximum: int | None = None) -> int:
    """An int >= 1 (and <= ``maximum`` when given), as an ``int``."""
    v = integer(name, value, minimum=1)
    return v if maximum is None else integer(name, v, maximum=maximum)


def nonnegative_int(name: str, value: Any, *, maximum: int | None = None) -> int:
    """An int >= 0 (and <= ``maximum`` when given), as an ``int``."""
    v = integer(name, value, minimum=0)
    return v if maximum is None else integer(name, v, maximum=maximum)


def divisor(name: str, value: int, of_name: str, of_value: int) -> int:
    """``value`` (already checked as an int >= 1) divides ``of_value`` (the argument
    ``of_name``), e.g. attention heads of a width; ValueError otherwise."""
    if of_value % value:
        raise ValueError(f"{name}: expected a divisor of {of_name} = {of_value}, got {value}")
    return value
