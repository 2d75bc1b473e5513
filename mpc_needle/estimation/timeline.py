"""Late and out-of-order camera frames: the filter runs in capture-time order.

Frames carry their capture time and reach the estimator after a latency
(100-300 ms for a tracker on a video stream), not necessarily in capture
order.  Two things must then hold:

* the measurement function of a frame is evaluated with the needle model as
  it was when the frame was captured (base pose and cut path at that time);
* the filter applies the frames in capture order, whatever their arrival order.

:class:`MeasurementTimeline` keeps, over a window of ``max_delay_s``, the
model's snapshot at each capture instant (recorded by the loop with
:meth:`~MeasurementTimeline.record_model`) and the frames already applied, with
the filter state after each.  A frame newer than the last applied one is
applied at once.  An older one rewinds the filter to its state before that
frame and re-applies it and the later frames in capture order, so the result
equals, to the last bit, what in-order arrival would have given.  Frames older
than the window (or captured when no model was recorded) and duplicates are
dropped and counted.  The current estimate is the motion model's prediction
from the newest applied frame to the present (:meth:`offset_at`).
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..errors import check_range
from .ukf import TissueMotionEstimator, UpdateReport, frame_arrays

__all__ = ["MeasurementTimeline", "TimelineStats", "time_key"]


def time_key(t_s: float) -> int:
    """Integer microseconds: capture times are compared on this key, free of float round-off."""
    return int(round(t_s * 1e6))


@dataclass(frozen=True)
class TimelineStats:
    """Counters of :class:`MeasurementTimeline`.

    Attributes
    ----------
    received : int
        Frames handed to :meth:`MeasurementTimeline.receive`.
    applied : int
        Frames applied for the first time.
    rewinds : int
        Frames that arrived after a newer one and made the filter rewind.
    reapplied : int
        Filter steps repeated because of rewinds.
    dropped_late : int
        Frames older than the window, or captured when no model was recorded.
    dropped_duplicate : int
        Frames whose capture time had been applied already.
    max_delay_s : float
        Longest capture-to-arrival delay seen, s.
    """

    received: int
    applied: int
    rewinds: int
    reapplied: int
    dropped_late: int
    dropped_duplicate: int
    max_delay_s: float

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class _Applied:
    key: int
    t_s: float
    points: np.ndarray
    arcs: np.ndarray
    x: np.ndarray  # filter state after this frame
    P: np.ndarray
    report: UpdateReport
    covariances: np.ndarray | None = None  # the tracker's per-point covariances, m²


class MeasurementTimeline:
    """Feeds timestamped frames to a :class:`TissueMotionEstimator` in capture order.

    Parameters
    ----------
    estimator : TissueMotionEstimator
        Its model is the one whose snapshots are recorded.
    max_delay_s : float
        Longest accepted capture-to-arrival delay, s; older frames are dropped.
    first_dt_s : float, optional
        Prediction interval before the first frame, s (default: the estimator's ``dt``).
    """

    def __init__(self, estimator: TissueMotionEstimator, max_delay_s: float = 0.5,
                 first_dt_s: float | None = None) -> None:
        check_range("max_delay_s", max_delay_s, 0.0, 10.0, "timeline", unit="s")
        self.estimator = estimator
        self.model = estimator.model
        self.max_delay_s = float(max_delay_s)
        self.first_dt_s = estimator.dt if first_dt_s is None else float(first_dt_s)
        self._snapshots: OrderedDict = OrderedDict()  # key -> ModelSnapshot, in time order
        self._applied: list[_Applied] = []
        self._base = (None, None, *estimator.state())  # (key, t, x, P) before the first kept frame
        self._now_key: int | None = None
        self._counts = dict(received=0, applied=0, rewinds=0, reapplied=0, dropped_late=0, dropped_duplicate=0)
        self._max_delay = 0.0

    # ------------------------------------------------------------------ public
    @property
    def time_s(self) -> float | None:
        """Capture time of the newest applied frame, s (None before the first)."""
        if self._applied:
            return self._applied[-1].t_s
        return self._base[1]

    def offset_at(self, t_s: float) -> np.ndarray:
        """Tissue translation (m) predicted at time ``t_s`` (s) from the newest applied frame."""
        t_last = self.time_s
        if t_last is None:
            return self.estimator.offset
        return self.estimator.offset_after(t_s - t_last)

    def stats(self) -> TimelineStats:
        """Counters so far."""
        return TimelineStats(**self._counts, max_delay_s=self._max_delay)

    def record_model(self, t_s: float) -> None:
        """Save the model as it is at time ``t_s`` (s), the capture time of a frame; forget what left the window."""
        key = time_key(t_s)
        self._snapshots[key] = self.model.snapshot()
        self._now_key = key
        horizon = key - time_key(self.max_delay_s)
        while self._snapshots and next(iter(self._snapshots)) < horizon:
            self._snapshots.popitem(last=False)
        while self._applied and self._applied[0].key < horizon:
            old = self._applied.pop(0)
            self._base = (old.key, old.t_s, old.x, old.P)

    def receive(self, capture_s: float, points_m: np.ndarray | None, arc_lengths_m: np.ndarray | None,
                arrival_s: float | None = None, covariances_m2: np.ndarray | None = None) -> UpdateReport | None:
        """Apply a frame captured at ``capture_s`` (s), whenever it arrives.

        Parameters
        ----------
        capture_s : float
            Capture time of the frame, s (a time given to :meth:`record_model`).
        points_m, arc_lengths_m : ndarray
            As for :meth:`TissueMotionEstimator.step`.
        arrival_s : float, optional
            Arrival time, s (default: the last time given to :meth:`record_model`).  The
            live model is taken to be in its state of that time only if it is the last
            recorded one; otherwise every frame is applied to its recorded snapshot.
        covariances_m2 : ndarray, shape (k, 3, 3), optional
            The tracker's covariance of each point, m² (default: the filter's isotropic measurement noise).

        Returns
        -------
        UpdateReport or None
            The report of this frame's filter step, or None if it was dropped.
        """
        self._counts["received"] += 1
        key = time_key(capture_s)
        now = self._now_key if arrival_s is None else time_key(arrival_s)
        if now is not None:
            self._max_delay = max(self._max_delay, (now - key) * 1e-6)
        keys = [a.key for a in self._applied]
        if key in keys:
            self._counts["dropped_duplicate"] += 1
            return None
        base_key = self._base[0]
        if key not in self._snapshots or (base_key is not None and key <= base_key):
            self._counts["dropped_late"] += 1
            return None
        pts, arcs = frame_arrays(points_m, arc_lengths_m)  # copies, checked before any state changes
        covs = None if covariances_m2 is None else np.array(covariances_m2, float)
        at = bisect.bisect(keys, key)
        live = now == self._now_key  # the live model is still as recorded at _now_key
        later = self._applied[at:]
        saved = (list(self._applied), self.estimator.state())
        try:
            if later:  # out of order: rewind to the state before this frame, re-apply it and the later ones
                del self._applied[at:]
                prev = self._applied[-1] if self._applied else None
                x, P = (prev.x, prev.P) if prev else (self._base[2], self._base[3])
                self.estimator.set_state(x, P)
            frames = [(key, capture_s, pts, arcs, covs)] + [(a.key, a.t_s, a.points, a.arcs, a.covariances)
                                                            for a in later]
            report = self._apply_in_order(frames, live)[0]
        except Exception:  # a frame the filter rejects leaves the timeline and the filter as they were
            self._applied[:] = saved[0]
            self.estimator.set_state(*saved[1])
            raise
        self._counts["applied"] += 1
        if later:
            self._counts["rewinds"] += 1
            self._counts["reapplied"] += len(later)
        return report

    # --------------------------------------------------------------- internals
    def _apply_in_order(self, frames: list, live: bool) -> list[UpdateReport]:
        """Filter steps for ``frames`` in order, each with the model as it was at its capture time.

        A frame of the live model's instant (``live`` and captured at ``_now_key``) is applied
        to the model as it is, if no earlier frame of the batch needed a restored snapshot.
        """
        reports = []
        current = None
        try:
            for key, t_s, pts, arcs, covs in frames:
                if current is None and (key != self._now_key or not live):
                    current = self.model.snapshot()  # to come back to the present afterwards
                if current is not None:
                    self.model.restore(self._snapshots[key])
                t_prev = self.time_s
                dt = self.first_dt_s if t_prev is None else t_s - t_prev
                rep = self.estimator.step(pts, arcs, dt=dt, covariances_m2=covs)
                x, P = self.estimator.state()
                self._applied.append(_Applied(key, t_s, pts, arcs, x, P, rep, covs))
                reports.append(rep)
        finally:
            if current is not None:
                self.model.restore(current)
        return reports
