"""The one exception the core raises for bad input, naming the offending field."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import fields
from typing import Any


class InputError(ValueError):
    """Input a caller can fix: ``field`` names what is wrong (dotted path, e.g. ``extrinsics``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def require_finite(field: str, value: float) -> float:
    """Return ``value`` as a float, or raise InputError if it is NaN, infinite or not a number."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(field, f"must be a number, got {value!r}") from None
    if number != number or number in (float("inf"), float("-inf")):
        raise InputError(field, f"must be finite, got {number}")
    return number


def require_finite_fields(instance: Any, prefix: str, names: Iterable[str] | None = None) -> None:
    """Check, and store as floats, the named fields (default: all) of a frozen dataclass instance."""
    for name in names if names is not None else [item.name for item in fields(instance)]:
        object.__setattr__(instance, name, require_finite(f"{prefix}.{name}", getattr(instance, name)))
