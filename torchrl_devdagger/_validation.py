"""Small helpers that turn bad user options into early, explicit errors."""
from __future__ import annotations

import math
import operator
from typing import Any, Iterable


def check_int(name: str, value: Any, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """Returns ``value`` as an int, or raises a ``ValueError`` naming the option.

    Examples:
        >>> check_int("collector.num_envs", 4, minimum=1, maximum=1000)
        4
    """
    if minimum is not None and maximum is not None:
        allowed = f"an integer in [{minimum}, {maximum}]"
    else:
        allowed = "an integer" + (f" >= {minimum}" if minimum is not None else "") + (f" <= {maximum}" if maximum is not None else "")
    if isinstance(value, bool):
        raise ValueError(f"{name}={value!r} is not allowed: it must be {allowed}.")
    try:
        value = operator.index(value)
    except TypeError:
        raise ValueError(f"{name}={value!r} is not allowed: it must be {allowed}.") from None
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise ValueError(f"{name}={value!r} is not allowed: it must be {allowed}.")
    return value


def check_bool(name: str, value: Any) -> bool:
    """Returns ``value`` if it is a bool (``true``/``false`` in YAML), or raises a ``ValueError`` naming the option.

    A string such as ``"false"`` is refused: ``bool("false")`` is ``True``.

    Examples:
        >>> check_bool("novice.mirror", False)
        False
    """
    if not isinstance(value, bool):
        raise ValueError(f"{name}={value!r} is not allowed: it must be true or false.")
    return value


def check_probability(name: str, value: Any) -> float:
    """Returns ``value`` as a float in [0, 1], or raises a ``ValueError`` naming the option."""
    try:
        if isinstance(value, bool):  # float(True) is 1.0: a flag is not a probability
            raise TypeError
        value_f = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name}={value!r} is not a number; pass a probability in [0, 1].") from None
    if not math.isfinite(value_f) or not 0.0 <= value_f <= 1.0:
        raise ValueError(f"{name}={value!r} is not allowed: it must be a probability in [0, 1].")
    return value_f


def check_positive(name: str, value: Any) -> float:
    """Returns ``value`` as a finite float > 0, or raises a ``ValueError`` naming the option."""
    try:
        if isinstance(value, bool):  # float(True) is 1.0: a flag is not a number
            raise TypeError
        value_f = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name}={value!r} is not a number; pass a finite number > 0.") from None
    if not math.isfinite(value_f) or value_f <= 0.0:
        raise ValueError(f"{name}={value!r} is not allowed: it must be a finite number > 0.")
    return value_f


def check_choice(name: str, value: Any, allowed: Iterable[str]) -> str:
    """Returns ``value`` if it is one of ``allowed``, or raises a ``ValueError`` listing them."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(
            f"{name}={value!r} is not allowed: choose one of {', '.join(map(repr, allowed))}."
        )
    return value
