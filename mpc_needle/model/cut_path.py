"""The rest cut path: the polyline the tip has cut, in the tissue's own frame."""

from __future__ import annotations

import numpy as np


class CutPath:
    """Order-1 spline of the rest position of the cut path (paper Section II-A).

    Nodes are (l_j, P_j): the curvilinear coordinate l (m, from the insertion
    point) at which the tip cut the point P_j (m).  Positions are stored in the
    tissue frame; the model adds the current tissue translation when it uses
    them.  Nodes only ever get appended, so withdrawing the needle never
    changes the path.

    Parameters
    ----------
    capacity : int
        Initial storage (grows as needed).
    counter : ndarray, optional
        A one-element float64 array to keep the node count in (the model's
        scalar state, shared with its compiled kernel); a private one by default.

    Notes
    -----
    The node arrays are reallocated when the capacity is exceeded;
    :attr:`generation` counts the reallocations, so that code holding pointers
    to them (the compiled kernel) knows when to take them again.
    """

    def __init__(self, capacity: int = 256, counter: np.ndarray | None = None) -> None:
        self._l = np.empty(capacity)
        self._p = np.empty((capacity, 3))
        self._slope = np.zeros((capacity, 3))  # slope of the segment starting at each node
        self._counter = np.zeros(1) if counter is None else counter
        self._counter[0] = 0.0
        self.generation = 0

    @property
    def count(self) -> int:
        """Number of nodes."""
        return int(self._counter[0])

    @count.setter
    def count(self, value: int) -> None:
        self._counter[0] = float(value)

    @property
    def capacity(self) -> int:
        """Nodes the present buffers hold."""
        return len(self._l)

    @property
    def buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The node arrays (l, P, slope) as stored, for the compiled kernel (valid until :attr:`generation` changes)."""
        return self._l, self._p, self._slope

    def reserve(self, capacity: int) -> None:
        """Make room for at least ``capacity`` nodes."""
        if capacity > len(self._l):
            n = max(capacity, 2 * len(self._l))
            for name in ("_l", "_p", "_slope"):
                old = getattr(self, name)
                new = np.zeros((n, *old.shape[1:]))
                new[: len(old)] = old
                setattr(self, name, new)
            self.generation += 1

    def assign(self, other: "CutPath") -> None:
        """Become a copy of ``other`` in place (the buffers stay, unless they must grow)."""
        self.reserve(other.capacity)
        k = other.capacity
        self._l[:k], self._p[:k], self._slope[:k] = other._l, other._p, other._slope
        self.count = other.count

    def append(self, l_m: float, point_m: np.ndarray) -> None:
        """Append node (l, P); l must exceed the last node's l."""
        if self.count and not l_m > self._l[self.count - 1]:
            raise ValueError(f"cut-path nodes must have increasing l (got {l_m} after {self._l[self.count - 1]})")
        if self.count == len(self._l):
            self.reserve(self.count + 1)
        k = self.count
        self._l[k] = l_m
        self._p[k] = point_m
        if k:
            self._slope[k - 1] = (self._p[k] - self._p[k - 1]) / (l_m - self._l[k - 1])
            self._slope[k] = self._slope[k - 1]  # extension beyond the end
        self.count += 1

    def replace_last(self, l_m: float, point_m: np.ndarray) -> None:
        """Move the last node to (l, P); l must exceed the previous node's l.

        Used only by the measured-tip correction of the cut-path end
        (:meth:`~mpc_needle.model.needle_model.NeedleModel.correct_cut_end`).
        """
        if self.count == 0:
            raise ValueError("the cut path has no node to replace")
        self.count -= 1
        try:
            self.append(l_m, point_m)
        except ValueError:
            self.count += 1
            raise

    def straighten(self, l_from: float) -> None:
        """Put the nodes between the node at ``l_from`` and the last node on the chord joining those two.

        Used only by the measured-tip correction: the path cut between two
        measured tips becomes the straight segment between them.
        """
        k = self.count
        i = int(np.searchsorted(self._l[:k], l_from - 1e-12))
        if i >= k - 2:
            return
        l0, l1 = self._l[i], self._l[k - 1]
        p0, p1 = self._p[i].copy(), self._p[k - 1].copy()
        w = (self._l[i + 1:k - 1] - l0) / (l1 - l0)
        self._p[i + 1:k - 1] = p0 + w[:, None] * (p1 - p0)
        self._slope[i:k - 1] = (p1 - p0) / (l1 - l0)
        self._slope[k - 1] = self._slope[k - 2]

    def truncate(self, count: int) -> None:
        """Drop the nodes after the first ``count`` (undoes a temporary :meth:`append`)."""
        if not 0 <= count <= self.count:
            raise ValueError(f"cannot truncate {self.count} nodes to {count}")
        self.count = count
        if count >= 2:
            self._slope[count - 1] = self._slope[count - 2]
        elif count == 1:
            self._slope[0] = 0.0

    def copy(self) -> "CutPath":
        """An independent copy."""
        out = CutPath(max(1, len(self._l)))
        out.assign(self)
        return out

    @property
    def l(self) -> np.ndarray:
        """Node coordinates l_j, m (read-only view)."""
        v = self._l[: self.count]
        v.flags.writeable = False
        return v

    @property
    def points(self) -> np.ndarray:
        """Node positions P_j in the tissue frame, m (read-only view)."""
        v = self._p[: self.count]
        v.flags.writeable = False
        return v

    @property
    def length(self) -> float:
        """l of the last node, m (0 when empty)."""
        return float(self._l[self.count - 1]) if self.count else 0.0

    def last(self) -> tuple[float, np.ndarray]:
        """The last node (l, P)."""
        return float(self._l[self.count - 1]), self._p[self.count - 1]

    def sample(self, l_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions c_T(l) and slopes dc_T/dl at coordinates ``l_m`` (m).

        Outside [0, length] the end segments are extended linearly.  With a
        single node the slope is zero.
        """
        k = self.count
        if k == 0:
            return np.zeros((len(l_m), 3)), np.zeros((len(l_m), 3))
        if k == 1:
            return np.broadcast_to(self._p[0], (len(l_m), 3)).copy(), np.zeros((len(l_m), 3))
        ls = self._l[:k]
        j = np.searchsorted(ls, l_m, side="right")
        j -= 1
        np.minimum(np.maximum(j, 0, out=j), k - 2, out=j)
        slope = self._slope[j]
        return self._p[j] + slope * (l_m - ls[j])[:, None], slope
