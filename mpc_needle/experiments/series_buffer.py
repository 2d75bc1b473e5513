"""Preallocated columns for a run's series: one row per control period, written in place."""

from __future__ import annotations

import numpy as np

__all__ = ["SeriesBuffer"]


class SeriesBuffer:
    """Named series, each a preallocated array that doubles when full.

    A series takes its row's shape and dtype from its first value (a float, a bool, an int or an array); a later
    value of a wider dtype (a float after ints, say) widens the series, as ``np.array`` would, and every value
    must have the first one's shape.  :meth:`arrays` gives what ``np.array`` of the list of the values would, for
    each series (an unwritten one: an empty float array).

    Parameters
    ----------
    names : iterable of str
        The series.
    capacity : int
        Rows preallocated for each series at its first value (doubled whenever they are used up).
    """

    def __init__(self, names, capacity: int = 256) -> None:
        self._names = tuple(names)
        self._capacity = max(1, int(capacity))
        self._data: dict[str, np.ndarray | None] = {k: None for k in self._names}
        self._count = {k: 0 for k in self._names}

    def append(self, name: str, value) -> None:
        """Write ``value`` as the next row of ``name``."""
        buf, k = self._data[name], self._count[name]
        v = np.asarray(value)
        if buf is None:
            buf = self._data[name] = np.empty((self._capacity, *v.shape), v.dtype)
        elif v.shape != buf.shape[1:]:
            raise ValueError(f"series {name!r}: a row of shape {v.shape}, not {buf.shape[1:]} as before")
        elif v.dtype != buf.dtype and np.result_type(buf.dtype, v.dtype) != buf.dtype:
            buf = self._data[name] = buf.astype(np.result_type(buf.dtype, v.dtype))
        if k == len(buf):
            grown = np.empty((2 * len(buf), *buf.shape[1:]), buf.dtype)
            grown[:k] = buf
            buf = self._data[name] = grown
        buf[k] = v
        self._count[name] = k + 1

    def last(self, name: str):
        """The latest row of ``name`` (a copy for an array row)."""
        k = self._count[name]
        if not k:
            raise IndexError(f"series {name!r} has no rows yet")
        return self._data[name][k - 1].copy()

    def rows(self, name: str) -> int:
        """Rows written to ``name``."""
        return self._count[name]

    def arrays(self) -> dict[str, np.ndarray]:
        """Each series as an array of its rows (a copy), in the order of the names."""
        return {k: (np.array([]) if self._data[k] is None else self._data[k][: self._count[k]].copy())
                for k in self._names}
