"""Camera frames on their way to the estimator: what a tracker reports, and the frames in flight.

A :class:`Frame` is what a tracker reports for one image pair: needle points
with their arc lengths, the capture time and the arrival time.  A
:class:`FrameQueue` holds frames in flight and hands them out in arrival
order (ties in capture order).
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass

import numpy as np

__all__ = ["Frame", "FrameQueue", "TIP_ARC_TOLERANCE_M"]

#: A frame's first point is the tip when its arc length is within this of L, m (a tracker reports s = L
#: computed in floating point).
TIP_ARC_TOLERANCE_M = 1e-9


@dataclass(frozen=True)
class Frame:
    """One tracked image pair, as the estimator receives it.

    Attributes
    ----------
    capture_s, arrival_s : float
        Capture time and arrival time, s.
    points_m : ndarray, shape (k, 3)
        Reported needle points, m (world), tip first; may hold outliers, NaN/inf and false detections.
    arc_lengths_m : ndarray, shape (k,)
        Reported arc length from the base of each point, m.
    covariances_m2 : ndarray, shape (k, 3, 3), or None
        The tracker's covariance of each point, m² (an ultrasound detector's); None: the estimator's own
        isotropic measurement noise.
    """

    capture_s: float
    arrival_s: float
    points_m: np.ndarray
    arc_lengths_m: np.ndarray
    covariances_m2: np.ndarray | None = None

    def tip(self, length_m: float) -> np.ndarray | None:
        """The measured tip (m), or None if the frame does not hold a finite point at s = L (``length_m``)."""
        arcs, pts = self.arc_lengths_m, self.points_m
        if len(arcs) and abs(arcs[0] - length_m) < TIP_ARC_TOLERANCE_M and np.all(np.isfinite(pts[0])):
            return pts[0]
        return None


class FrameQueue:
    """Frames in flight, handed out by :meth:`step` in arrival order (then capture order)."""

    def __init__(self) -> None:
        self._heap: list = []
        self._count = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, frame: Frame) -> None:
        """Send a frame; it arrives at ``frame.arrival_s``."""
        heapq.heappush(self._heap, (frame.arrival_s, frame.capture_s, next(self._count), frame))

    def step(self, t_s: float) -> tuple[Frame, ...]:
        """The frames that have arrived by time ``t_s`` (s, within 1 ns), oldest arrival first."""
        out = []
        while self._heap and self._heap[0][0] <= t_s + 1e-9:
            out.append(heapq.heappop(self._heap)[3])
        return tuple(out)
