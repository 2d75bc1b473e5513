"""The sensing chain under 3-D ultrasound: the probe sweeping the plant, the needle detector, latency.

:class:`UltrasoundFeed` stands where :class:`~mpc_needle.sim.camera_feed.CameraFeed` stands in a simulation
(``tracker = "ultrasound"``).  Every control period the probe images the slices due
(:class:`~mpc_needle.sim.ultrasound_probe.UltrasoundProbe`); when a volume's sweep is complete the detector
tracks the needle in it (:class:`~mpc_needle.ultrasound.tracker.VolumeTracker`: the region the caller's
prediction sets, the detector, the gate), and the detected points, with their covariances, are sent as a
frame captured at the middle of the sweep that arrives after the probe's latency.

Every ``full_volume_every``-th volume is also searched whole, the baseline: its errors and times are
reported beside the region's (the whole-volume result is never sent).  The plant's truth is used only for
those error statistics: the tip at each volume's capture time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import check_range
from ..estimation.timeline import time_key
from ..ultrasound.detection import NeedleDetection
from ..ultrasound.tracker import MIN_VISIBLE_M, TrackerSettings, VolumeTracker
from ..ultrasound.volume import Volume
from .camera_feed import FeedStep
from .frames import Frame, FrameQueue
from .random_streams import stream
from .ultrasound_probe import UltrasoundProbe
from .ultrasound_settings import UltrasoundSettings

__all__ = ["UltrasoundTracking", "UltrasoundFeed", "UltrasoundFrame", "GROSS_FAILURE_M"]

#: A volume whose detected tip is farther than this from the true tip is a gross failure, m (as is one where
#: no needle was found).
GROSS_FAILURE_M = 3e-3


@dataclass(frozen=True)
class UltrasoundTracking:
    """The ultrasound tracker of a simulation: the probe and the scene, and the lab's volume tracker.

    Attributes
    ----------
    scanner : UltrasoundSettings
        The probe's pose and sweep, image formation and distractors.
    tracker : TrackerSettings
        The volume tracker: search region, detector, gate.
    full_volume_every : int
        Every n-th volume is also searched whole, the baseline (0: never; its result is never sent).
    keep_volume : int or None
        Keep this volume (index) with its detections, to be drawn.
    keep_every : int
        Also keep every n-th volume in :attr:`UltrasoundFeed.kept_frames` (0: none), for an animation.
    """

    scanner: UltrasoundSettings = field(default_factory=UltrasoundSettings)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    full_volume_every: int = 1
    keep_volume: int | None = None
    keep_every: int = 0

    def __post_init__(self) -> None:
        src = "ultrasound tracking"
        check_range("full_volume_every", self.full_volume_every, 0, 100000, src, integer=True)
        check_range("keep_every", self.keep_every, 0, 100000, src, integer=True)
        if self.keep_volume is not None:
            check_range("keep_volume", self.keep_volume, 0, 10 ** 9, src, integer=True)


@dataclass(frozen=True, eq=False)
class UltrasoundFrame:
    """One volume with what was found in it, kept to be drawn (:func:`mpc_needle.plotting.ultrasound.plot_volume`).

    Attributes
    ----------
    index : int
    volume : Volume
    detection : NeedleDetection
        With the predicted region (or whole, if there was no prediction yet).
    predicted_m : ndarray, shape (m, 3), or None
        The predicted needle that set the region.
    region_centre_m, region_radius_m : ndarray or None
        The region's centreline (m, 3) and radius (m,), m.
    true_m : ndarray, shape (n, 3)
        The plant's needle at the volume's capture time, m.
    """

    index: int
    volume: Volume
    detection: NeedleDetection
    predicted_m: np.ndarray | None
    region_centre_m: np.ndarray | None
    region_radius_m: np.ndarray | None
    true_m: np.ndarray


def _stats(errors: list[float], found: list[bool]) -> dict:
    """Median and 95th percentile of the tip errors of the volumes where a needle was found (mm), the share of
    those volumes, and the share of gross failures among all (> 3 mm off, or not found); None if not measured."""
    if not found:
        return {"tip_error_median_mm": None, "tip_error_p95_mm": None, "gross_failure_rate": None, "found_rate": None,
                "volumes": 0, "tip_errors_mm": []}
    e = np.array(errors, float)
    hit = np.array(found, bool)
    return {"tip_error_median_mm": float(1e3 * np.median(e[hit])) if hit.any() else None,
            "tip_error_p95_mm": float(1e3 * np.percentile(e[hit], 95)) if hit.any() else None,
            "gross_failure_rate": float(np.mean(~hit | (e > GROSS_FAILURE_M))), "found_rate": float(hit.mean()),
            "volumes": int(len(e)), "tip_errors_mm": [round(1e3 * x, 4) if f else None for x, f in zip(e, hit)]}


class UltrasoundFeed:
    """The sensing chain under ultrasound; the interface of :class:`~mpc_needle.sim.camera_feed.CameraFeed`.

    Parameters
    ----------
    settings : UltrasoundTracking
    seed : int
        The run's seed (the scene, the receiver noise and RANSAC's samples).
    period_s : float
        The caller's step, s.
    needle_length_m, needle_diameter_m : float
        The needle's length and outer diameter, m (known to a lab).
    insertion_axis : array_like, shape (3,)
        The robot's insertion direction (the whole-volume search's expected axis).
    surface_point_m, surface_normal : array_like, shape (3,)
        The plant's tissue surface at rest (where the scene has tissue).
    """

    #: :class:`~mpc_needle.experiments.closed_loop.ClosedLoop` gives trackers that search a predicted region
    #: the prediction.
    films_images = True

    def __init__(self, settings: UltrasoundTracking, seed: int, *, period_s: float, needle_length_m: float,
                 needle_diameter_m: float, insertion_axis, surface_point_m, surface_normal) -> None:
        self.settings = settings
        self.tracker = self  # what a CameraFeed's callers read the summary from
        self.probe = UltrasoundProbe(settings.scanner, seed, period_s=period_s, surface_point_m=surface_point_m,
                                     surface_normal=surface_normal, needle_diameter_m=needle_diameter_m)
        self.length_m = float(needle_length_m)
        self.volume_tracker = VolumeTracker(settings.tracker, needle_length_m, insertion_axis, surface_point_m,
                                            surface_normal, stream("ultrasound-detect", seed))
        self.queue = FrameQueue()
        # step time (time_key) -> the plant then: its tip (m), inserted length (m), and needle points if kept
        self._truth: dict[int, tuple[np.ndarray, float, np.ndarray | None]] = {}
        self._last = Frame(0.0, 0.0, np.zeros((0, 3)), np.zeros(0))
        self._count = 0
        self._err: list[float] = []
        self._found: list[bool] = []
        self._err_full: list[float] = []
        self._found_full: list[bool] = []
        self._ms: list[float] = []
        self._ms_full: list[float] = []
        self._searched: list[float] = []
        self.kept: UltrasoundFrame | None = None
        self.kept_frames: list[UltrasoundFrame] = []
        self.completed: list[Volume] = []  # the volumes the last step completed (to be saved, e.g.)
        self.volume_ms: list[float] = []  # simulation time per volume, ms
        self._sweep_s = 0.0

    def step(self, t_s: float, phantom, image: bool = True, prediction=None) -> FeedStep:
        """Sweep the slices due at ``t_s`` (s); detect in a completed volume; what arrived by then.

        ``image`` is ignored: the probe sweeps at its own volume rate."""
        clean, sent = self.capture(t_s, phantom, image, prediction)
        return FeedStep(clean, sent, self.arrivals(t_s))

    def capture(self, t_s: float, phantom, image: bool = True, prediction=None) -> tuple[Frame, Frame | None]:
        """Sweep and detect (as :meth:`step`) without handing out arrivals: (the last detection, the sent frame)."""
        key = time_key(t_s)
        state = phantom.model.state
        inserted = float(state.inserted_length_m)
        needle = None
        if self.settings.keep_volume is not None or self.settings.keep_every:
            needle = phantom.model.points(np.linspace(self.length_m - inserted, self.length_m, 40))
        self._truth[key] = (np.asarray(state.tip, float).copy(), inserted, needle)
        horizon = key - time_key(2.0 * self.probe.volume_period_s) - 1
        for old in [k for k in self._truth if k < horizon]:
            del self._truth[old]
        t0 = time.perf_counter()
        volumes = self.probe.sweep(t_s, phantom)
        self.completed = volumes
        self._sweep_s += time.perf_counter() - t0
        sent = None
        if volumes:  # the slices of a volume are imaged over the steps of its sweep
            self.volume_ms.append(1e3 * self._sweep_s / len(volumes))
            self._sweep_s = 0.0
        for vol in volumes:
            sent = self._detect(vol, prediction)
            self.queue.push(sent)
            if len(sent.points_m):
                self._last = Frame(sent.capture_s, sent.capture_s, sent.points_m, sent.arc_lengths_m,
                                   sent.covariances_m2)
        clean = Frame(t_s, t_s, self._last.points_m, self._last.arc_lengths_m)
        return clean, sent

    def arrivals(self, t_s: float) -> tuple[Frame, ...]:
        """The volumes' frames that have reached the estimator by ``t_s`` (s), in arrival order."""
        return self.queue.step(t_s)

    def _detect(self, vol: Volume, prediction) -> Frame:
        s = self.settings
        step = self.volume_tracker.track(vol, prediction)
        det, tube = step.detection, step.tube
        truth, inserted, needle = self._truth.get(time_key(vol.capture_s), (None, 0.0, None))
        if truth is not None and inserted >= MIN_VISIBLE_M:  # the truth, for the statistics
            self._err.append(float(np.linalg.norm(det.tip_m - truth)) if det.found else np.inf)
            self._found.append(det.found)
            if step.searched:
                self._ms.append(det.ms)
                self._searched.append(det.searched_fraction)
            if s.full_volume_every and self._count % s.full_volume_every == 0:
                full = self.volume_tracker.detect_whole(vol)
                self._err_full.append(float(np.linalg.norm(full.tip_m - truth)) if full.found else np.inf)
                self._found_full.append(full.found)
                self._ms_full.append(full.ms)
        keep = s.keep_volume is not None and self._count == s.keep_volume
        animated = s.keep_every and self._count % s.keep_every == 0
        if keep or animated:
            frame = UltrasoundFrame(self._count, vol, det, None if prediction is None else prediction[0],
                                    None if tube is None else tube.centre_m, None if tube is None else tube.radius_m,
                                    np.zeros((0, 3)) if needle is None else needle)
            if keep:
                self.kept = frame
            if animated:
                self.kept_frames.append(frame)
        self._count += 1
        return Frame(vol.capture_s, vol.arrival_s, det.points_m, det.arc_lengths_m, det.covariances_m2)

    def summary(self) -> dict:
        """The ``"ultrasound"`` object of ``track --json``: with the predicted region, the tip errors of the volumes
        where a needle was found (median, 95th percentile, mm), the share found, and the share of gross failures
        (> 3 mm off, or not found) among all; the same with the suffix ``_full`` for the whole-volume baseline;
        every volume's tip error (mm, null where nothing was found: ``tip_errors_mm`` and ``tip_errors_mm_full``,
        to pool over runs); the times to detect (median, ms), the searched share of the volume, the volumes
        counted, the detections not sent because their tip was inconsistent with the prediction (``gated``; they
        count as not found) and the simulation's time per volume (ms).  Volumes captured before the run, or
        before 1 cm of the needle was in the tissue, are not counted."""
        reg = _stats(self._err, self._found)
        full = _stats(self._err_full, self._found_full)
        med = lambda v: float(np.median(v)) if v else None  # noqa: E731
        return {"kind": "ultrasound",
                "tip_error_median_mm": reg["tip_error_median_mm"], "tip_error_p95_mm": reg["tip_error_p95_mm"],
                "gross_failure_rate": reg["gross_failure_rate"], "found_rate": reg["found_rate"],
                "volumes": reg["volumes"], "gated": int(self.volume_tracker.gated),
                "tip_errors_mm": reg["tip_errors_mm"],
                "tip_error_median_mm_full": full["tip_error_median_mm"],
                "tip_error_p95_mm_full": full["tip_error_p95_mm"],
                "gross_failure_rate_full": full["gross_failure_rate"], "found_rate_full": full["found_rate"],
                "volumes_full": full["volumes"], "tip_errors_mm_full": full["tip_errors_mm"],
                "detect_ms": med(self._ms), "detect_full_ms": med(self._ms_full),
                "searched_fraction": med(self._searched), "volume_ms": med(self.volume_ms),
                "volume_rate_hz": float(self.settings.scanner.probe.volume_rate_hz),
                "latency_s": float(self.settings.scanner.probe.latency_s)}
