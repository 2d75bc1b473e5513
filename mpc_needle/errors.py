"""Exceptions raised for invalid user input."""

from __future__ import annotations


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
