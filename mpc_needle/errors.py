"""Exceptions raised for invalid user input, and the checks that raise them.

Every check names the offending field as the library spells it (a dataclass
field, a TOML key), never a command-line flag: the CLI maps fields to its
flags when it reports an error (:func:`mpc_needle.cli.main`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from numbers import Integral, Real


class ParameterError(ValueError):
    """A user-supplied value is outside its allowed range.

    Parameters
    ----------
    field : str
        Name of the offending field (as spelled in the parameter file or the settings class).
    value : object
        The value that was given.
    allowed : str
        Human-readable description of the allowed range.
    source : str, optional
        Where the value came from (file path, model name, settings class).
    """

    def __init__(self, field: str, value: object, allowed: str, source: str | None = None) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}invalid {field} = {value!r}; allowed: {allowed}")


def _is_real(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, Real)


def check_finite(name: str, value: object, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite real number (booleans excluded)."""
    if not _is_real(value) or not math.isfinite(value):
        raise ParameterError(name, value, "a finite number", source)


def check_positive(name: str, value: object, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite number > 0."""
    check_finite(name, value, source)
    if not value > 0:
        raise ParameterError(name, value, "a finite number > 0", source)


def _number(x: float) -> str:
    return f"{x:g}"


def range_text(name: str, low: float | None, high: float | None, unit: str = "", *, integer: bool = False,
               low_open: bool = False, high_open: bool = False) -> str:
    """The allowed range in words, e.g. ``"1 <= frame_rate_hz <= 1000 Hz"`` or ``"integer horizon_steps >= 1"``."""
    left = f"{_number(low)} {'<' if low_open else '<='} " if low is not None else ""
    right = f" {'<' if high_open else '<='} {_number(high)}" if high is not None else ""
    text = f"{'integer ' if integer else ''}{left}{name}{right}"
    if low is not None and high is None:
        text = f"{'integer ' if integer else ''}{name} {'>' if low_open else '>='} {_number(low)}"
    return f"{text} {unit}".rstrip() if unit else text


def check_range(name: str, value: object, low: float | None = None, high: float | None = None,
                source: str | None = None, *, unit: str = "", integer: bool = False, low_open: bool = False,
                high_open: bool = False) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite number within [``low``, ``high``].

    Parameters
    ----------
    name : str
        Field name, reported in the error.
    value : object
        The value to check; booleans are never numbers.
    low, high : float or None
        Bounds (None: unbounded on that side), in ``unit``.
    source : str, optional
        Where the value came from (the settings class, a file).
    unit : str
        SI unit of the bounds, for the message (``"m"``, ``"Hz"``).
    integer : bool
        The value must also be an integer.
    low_open, high_open : bool
        The bound itself is excluded.
    """
    ok = _is_real(value) and math.isfinite(value) and (not integer or isinstance(value, Integral))
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        raise ParameterError(name, value, range_text(name, low, high, unit, integer=integer, low_open=low_open,
                                                     high_open=high_open), source)


def check_choice(name: str, value: object, choices: Iterable, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is one of ``choices``."""
    options = tuple(choices)
    if isinstance(value, bool) != any(isinstance(c, bool) for c in options) or value not in options:
        raise ParameterError(name, value, " | ".join(str(c).lower() if isinstance(c, bool) else str(c)
                                                     for c in options), source)


def check_seed(value: object, source: str | None = None) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a seed numpy accepts: an integer in [0, 2^63)."""
    if isinstance(value, bool) or not isinstance(value, Integral) or not 0 <= value < 2 ** 63:
        raise ParameterError("seed", value, "an integer >= 0", source)


def prediction_arrays(mean_points_m, covariances_m2, source: str):
    """A predicted needle's points (m, 3) and their covariances (m, 3, 3) as float arrays, checked: at least two
    points, one covariance each, all finite; else a :class:`ParameterError` on ``prediction``."""
    import numpy as np

    mean = np.asarray(mean_points_m, float).reshape(-1, 3)
    cov = np.asarray(covariances_m2, float).reshape(-1, 3, 3)
    if len(mean) < 2 or len(cov) != len(mean) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ParameterError("prediction", (mean.shape, cov.shape), "finite points (m >= 2, 3) and covariances "
                             "(m, 3, 3)", source)
    return mean, cov
