"""Argument checks shared by the package: each returns the value (normalised) or raises a ``ValueError`` naming it.

Every public constructor and entry point validates with these, before any state changes, so that bad input
fails with one message that names the argument, what was expected and what was seen.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from numbers import Integral, Real
from typing import Any

import torch

__all__ = [
    "check_finite_tensor",
    "check_integer",
    "check_one_of",
    "check_probability",
    "check_real",
]


def check_integer(name: str, value: Any, *, minimum: int | None = 1, maximum: int | None = None) -> int:
    """An integer (bools refused) within ``[minimum, maximum]``; ``minimum=1`` by default (a positive integer).

    Examples:
        >>> check_integer("horizon", 3)
        3
        >>> check_integer("horizon", 0)
        Traceback (most recent call last):
        ...
        ValueError: horizon must be a positive integer, got 0.
    """
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{name} must be {_integer_range(minimum, maximum)}, got {value!r}.")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be {_integer_range(minimum, maximum)}, got {value!r}.")
    return int(value)


def _integer_range(minimum: int | None, maximum: int | None) -> str:
    if minimum == 1 and maximum is None:
        return "a positive integer"
    if minimum == 0 and maximum is None:
        return "a non-negative integer"
    if maximum is None:
        return f"an integer >= {minimum}"
    if minimum is None:
        return f"an integer <= {maximum}"
    return f"an integer in [{minimum}, {maximum}]"


def check_real(
    name: str,
    value: Any,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    open_minimum: bool = False,
    open_maximum: bool = False,
) -> float:
    """A finite real number within the given bounds (``open_*`` excludes the bound itself).

    Examples:
        >>> check_real("temperature", 0.5, minimum=0.0)
        0.5
        >>> check_real("discount", 1.5, minimum=0.0, maximum=1.0)
        Traceback (most recent call last):
        ...
        ValueError: discount must be a finite number in [0.0, 1.0], got 1.5.
    """
    low = "(" if open_minimum else "["
    high = ")" if open_maximum else "]"
    if minimum is not None and maximum is not None:
        want = f"a finite number in {low}{minimum}, {maximum}{high}"
    elif minimum is not None:
        want = f"a finite number {'>' if open_minimum else '>='} {minimum}"
    elif maximum is not None:
        want = f"a finite number {'<' if open_maximum else '<='} {maximum}"
    else:
        want = "a finite number"
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be {want}, got {value!r}.")
    too_low = minimum is not None and (value <= minimum if open_minimum else value < minimum)
    too_high = maximum is not None and (value >= maximum if open_maximum else value > maximum)
    if too_low or too_high:
        raise ValueError(f"{name} must be {want}, got {value!r}.")
    return float(value)


def check_probability(name: str, value: Any, *, allow_zero: bool = True) -> float:
    """A number in ``[0, 1]`` (``(0, 1]`` with ``allow_zero=False``)."""
    return check_real(name, value, minimum=0.0, maximum=1.0, open_minimum=not allow_zero)


def check_one_of(name: str, value: Any, choices: Collection[Any]) -> Any:
    """``value`` if it is one of ``choices``.

    Examples:
        >>> check_one_of("sphere_map", "mercator", ("stereographic", "geodesic"))
        Traceback (most recent call last):
        ...
        ValueError: sphere_map must be one of ['stereographic', 'geodesic'], got 'mercator'.
    """
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}.")
    return value


def check_finite_tensor(name: str, value: Any, *, floating: bool = True) -> torch.Tensor:
    """A tensor (floating-point unless ``floating=False``) holding no nan or inf.

    Examples:
        >>> check_finite_tensor("observation", torch.tensor([0.0, float("nan")]))
        Traceback (most recent call last):
        ...
        ValueError: observation holds 1 non-finite value(s) (nan or inf) in a tensor of shape (2,).
    """
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}.")
    if floating and not value.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {value.dtype}.")
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise ValueError(
            f"{name} holds {bad} non-finite value(s) (nan or inf) in a tensor of shape {tuple(value.shape)}."
        )
    return value
