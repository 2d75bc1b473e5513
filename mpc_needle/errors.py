"""Exceptions raised for invalid user input."""

from __future__ import annotations

import math
from numbers import Integral, Real


class ParameterError(ValueError):
    """A user-supplied value is outside its allowed range.

    Parameters
    ----------
    field : str
        Name of the offending field (as spelled in the parameter file or CLI).
    value : object
        The value that was given.
    allowed : str
        Human-readable description of the allowed range.
    source : str, optional
        Where the value came from (file path, model name, CLI option).
    """

    def __init__(self, field: str, value: object, allowed: str, source: str | None = None) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}invalid {field} = {value!r}; allowed: {allowed}")


def check_finite(name: str, value: object, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite real number (booleans excluded)."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise ParameterError(name, value, "a finite number", source)


def check_positive(name: str, value: object, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite number > 0."""
    check_finite(name, value, source)
    if not value > 0:
        raise ParameterError(name, value, "a finite number > 0", source)


def check_seed(value: object, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a seed numpy accepts: an integer in [0, 2^63)."""
    if isinstance(value, bool) or not isinstance(value, Integral) or not 0 <= value < 2 ** 63:
        raise ParameterError("seed", value, "an integer >= 0", source)
