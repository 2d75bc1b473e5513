"""The estimator's model kept up to date: odometry, visual updates, and the one writer of its tissue translation.

Every experiment updates its model the same way, once per camera frame or
control period (:meth:`ModelUpdater.step`):

1. if the UKF's motion model predicts motion (constant velocity, periodic),
   the tissue translation is moved to its prediction for now;
2. the model takes the base pose from odometry (:meth:`NeedleModel.update`);
3. at a capture instant the model is recorded for late frames
   (:meth:`MeasurementTimeline.record_model`);
4. the frames that arrived are applied: to the UKF through the timeline
   (capture-time order, each with the model of its capture) and, for the
   paper's update cases 3 and 5, by moving the cut-path end to the measured
   tip (:meth:`NeedleModel.correct_cut_end`);
5. if any frame arrived, the model takes the estimate and is solved again
   (:meth:`NeedleModel.refresh`).

The paper's update cases are the four combinations of ``estimator`` (the
UKF, cases 4 and 5) and ``correct_cut_end`` (cases 3 and 5); with neither
(case 2) frames are ignored.

This class is the only writer of the model's live tissue translation.
Look-aheads (:meth:`forecast`, and the predictive controller's rollout) move
it on a snapshot that they restore.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import check_range
from ..model.needle_model import NeedleModel, ShapeState
from .timeline import MeasurementTimeline, time_key
from .ukf import TissueMotionEstimator, UpdateReport

__all__ = ["ModelUpdater", "ModelUpdate", "TIP_GATE_M"]

#: Without a filter to gate it (case 3), a measured tip farther than this from the model tip (m) is
#: taken for a false detection and does not move the cut-path end.  It lies above the clean runs' case-3 tip
#: errors, so they are unchanged; an outlier landing within it of the model tip is still accepted
#: (docs/notes/2026-12-25-tuned-defaults.md gives the measurement).
TIP_GATE_M = 0.01


@dataclass(frozen=True)
class ModelUpdate:
    """What one :meth:`ModelUpdater.step` did.

    Attributes
    ----------
    frames : tuple of Frame
        The frames applied in this step (arrival order), empty if none arrived or the updater ignores frames.
    reports : tuple of UpdateReport or None
        The UKF's report of each frame (None without a UKF, or for a frame the timeline dropped as too late).
    corrected : int
        Frames whose measured tip moved the cut-path end (cases 3 and 5).
    """

    frames: tuple
    reports: tuple
    corrected: int = 0

    @property
    def delivered(self) -> bool:
        """A frame was applied, so the model was solved again with the estimate."""
        return bool(self.frames)


class ModelUpdater:
    """Odometry and visual feedback into the estimator's needle model (see the module notes).

    Parameters
    ----------
    model : NeedleModel
        The estimator's model.
    estimator : TissueMotionEstimator, optional
        The UKF on the tissue translation (paper cases 4 and 5); its model must be ``model``.
    correct_cut_end : bool
        Move the cut-path end to each measured tip (paper cases 3 and 5).
    max_delay_s : float
        Frames arriving later than this after their capture are dropped, s.
    first_dt_s : float, optional
        Prediction interval of the UKF before its first frame, s (default: the filter's ``dt``).

    Examples
    --------
    The tissue has moved 1 mm along x and the tracker sees three needle points at 30 Hz: after ten frames the
    model's tissue translation is the measured one, to a few micrometres.

    >>> import numpy as np
    >>> import mpc_needle as mn
    >>> model = mn.NeedleModel(mn.load_needle("chiba-22g"), mn.load_tissue("gelatin-phantom"))
    >>> p, R = model.initial_pose()
    >>> _ = model.update(p + 0.04 * R[:, 2], R)                  # 4 cm into the tissue
    >>> updater = mn.ModelUpdater(model, mn.TissueMotionEstimator(model))
    >>> arcs = np.array([0.10, 0.11, model.needle.length_m])     # tracked points' arc lengths from the base, m
    >>> seen = model.points_at(arcs, tissue_offset=np.array([1e-3, 0.0, 0.0]))
    >>> for k in range(10):
    ...     t = k / 30                                           # captured and arrived at t, s
    ...     update = updater.step(t, model.position, model.rotation, [mn.Frame(t, t, seen, arcs)])
    >>> update.delivered, update.reports[0].used
    (True, 3)
    >>> print(f"{1e3 * model.tissue_offset[0]:.2f} mm")
    1.00 mm
    """

    def __init__(self, model: NeedleModel, estimator: TissueMotionEstimator | None = None, *,
                 correct_cut_end: bool = False, max_delay_s: float = 0.5, first_dt_s: float | None = None) -> None:
        check_range("max_delay_s", max_delay_s, 0.0, 10.0, "model updater", unit="s")
        if estimator is not None and estimator.model is not model:
            raise ValueError("the estimator must filter the updater's own model")
        self.model = model
        self.estimator = estimator
        self.correct_cut_end = bool(correct_cut_end)
        self.max_delay_s = float(max_delay_s)
        self.timeline = MeasurementTimeline(estimator, max_delay_s, first_dt_s=first_dt_s) \
            if estimator is not None else None
        self._tips: OrderedDict = OrderedDict()  # capture key -> model tip after that step (late tips)
        self._last_corrected_s = -np.inf

    # ----------------------------------------------------------------- queries
    @property
    def active(self) -> bool:
        """The updater uses frames (a UKF or the cut-end correction); otherwise it only follows the odometry."""
        return self.estimator is not None or self.correct_cut_end

    @property
    def predicts_motion(self) -> bool:
        """The UKF's motion model moves the translation between frames (constant velocity, periodic)."""
        return self.estimator is not None and self.estimator.settings.predicts_motion

    @property
    def last_frame_s(self) -> float | None:
        """Capture time of the newest frame applied to the UKF, s (None before the first or without a UKF)."""
        return self.timeline.time_s if self.timeline is not None else None

    def offset_at(self, t_s: float) -> np.ndarray:
        """The tissue translation (m) the estimate predicts at time ``t_s`` (s); the model's own without a UKF."""
        if self.timeline is None:
            return self.model.tissue_offset
        return self.timeline.offset_at(t_s)

    def offset_forecast(self, t_s: float) -> Callable[[float], np.ndarray] | None:
        """``tau -> translation (m) predicted tau seconds after t_s`` for look-aheads, or None if the motion
        model predicts no motion (the translation then stays as it is)."""
        if not self.predicts_motion or self.last_frame_s is None:
            return None
        timeline = self.timeline
        return lambda tau: timeline.offset_at(t_s + tau)

    def tip_at(self, capture_s: float) -> np.ndarray | None:
        """The model tip (m) after the step at time ``capture_s`` (s), and after the update of a frame captured then
        (if that frame came late, as shifted by :meth:`_shift_late_tips`), if still kept (``max_delay_s``)."""
        return self._tips.get(time_key(capture_s))

    # -------------------------------------------------------------------- step
    def step(self, t_s: float, position: np.ndarray, rotation: np.ndarray, frames: Sequence = (), *,
             capture: bool = True, before_frames: Callable[[NeedleModel], None] | None = None) -> ModelUpdate:
        """Update the model at time ``t_s`` (s): predicted translation, odometry pose, then the frames that arrived.

        Parameters
        ----------
        t_s : float
            The present time, s.
        position : array_like, shape (3,)
            Base position from odometry, m.
        rotation : array_like, shape (3, 3)
            Base rotation from odometry.
        frames : sequence of Frame
            Frames that arrived since the last step (any capture times), in arrival order.
        capture : bool
            ``t_s`` is a capture instant: record the model for frames captured now that arrive late.
        before_frames : callable, optional
            Called with the model after the odometry update and before the frames are applied,
            if any are (e.g. to measure what the commands alone did).

        Returns
        -------
        ModelUpdate
        """
        model, timeline = self.model, self.timeline
        if self.predicts_motion and timeline.time_s is not None:
            model.tissue_offset = timeline.offset_at(t_s)
        model.update(position, rotation)
        if timeline is not None and capture:
            timeline.record_model(t_s)
        if not (self.active and frames):
            self._keep_tip(t_s)
            return ModelUpdate((), ())
        if before_frames is not None:
            before_frames(model)
        tip_before = model.state.tip.copy()
        reports: list[UpdateReport | None] = []
        corrected = 0
        length = model.needle.length_m
        for f in frames:
            reports.append(timeline.receive(f.capture_s, f.points_m, f.arc_lengths_m, arrival_s=t_s,
                                            covariances_m2=getattr(f, "covariances_m2", None))
                           if timeline is not None else None)
            if timeline is not None:  # a measured tip goes into the tissue frame of the updated estimate
                model.tissue_offset = self.estimator.offset
            if self.correct_cut_end:
                corrected += self._correct(f.tip(length), f.capture_s, t_s)
        if timeline is not None:
            model.tissue_offset = timeline.offset_at(t_s)
        model.refresh()
        self._shift_late_tips(frames, t_s, model.state.tip - tip_before)
        self._keep_tip(t_s)
        return ModelUpdate(tuple(frames), tuple(reports), corrected)

    def _shift_late_tips(self, frames: Sequence, t_s: float, shift: np.ndarray) -> None:
        """Move the kept tip of each late frame's capture by what the frames just did to the model (``shift``, m).

        :meth:`tip_at` then gives, for a late frame as for one on time, the model tip at its capture *after* its
        update: the tip's shift over the frame's latency (a period or a few) stands in for the shift at the
        capture.  Without this a late frame's measured-minus-model tip would hold the whole innovation."""
        now = time_key(t_s)
        for f in frames:
            key = time_key(f.capture_s)
            if key != now and key in self._tips:
                self._tips[key] = self._tips[key] + shift

    def _correct(self, tip: np.ndarray | None, capture_s: float, t_s: float) -> bool:
        """Move the cut-path end to a measured tip (case 3); a late tip is carried forward by the model tip's
        motion since its capture.  Only tips newer than the last correction, and within :data:`TIP_GATE_M`
        of the model tip, are used."""
        if tip is None or not capture_s > self._last_corrected_s:
            return False
        now = self.model.state.tip
        if capture_s < t_s:
            then = self.tip_at(capture_s)
            if then is None:  # older than the kept history: too late to use
                return False
            tip = tip + (now - then)
        if not np.linalg.norm(tip - now) < TIP_GATE_M:
            return False
        self.model.correct_cut_end(tip)
        self._last_corrected_s = capture_s
        return True

    def _keep_tip(self, t_s: float) -> None:
        key = time_key(t_s)
        self._tips[key] = self.model.state.tip.copy()
        horizon = key - time_key(self.max_delay_s)
        while self._tips and next(iter(self._tips)) < horizon:
            self._tips.popitem(last=False)

    def forecast(self, poses: Sequence[tuple[float, np.ndarray, np.ndarray]]) -> ShapeState:
        """The shape after driving the model through ``poses`` (time s, position m, rotation), predicting the
        tissue translation with the UKF's motion model and without any frame; the model is left unchanged."""
        model = self.model
        snap = model.snapshot()
        try:
            for t_s, p, R in poses:
                if self.predicts_motion and self.timeline.time_s is not None:
                    model.tissue_offset = self.timeline.offset_at(t_s)
                model.update(p, R)
            return model.state
        finally:
            model.restore(snap)
