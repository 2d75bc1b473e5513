"""Visual feedback from rendered images: the plant filmed by the true cameras, tracked with the lab calibration.

:class:`ImagePipeline` is the ``tracker = "images"`` of the simulations.  Each frame it renders the plant's
needle (:class:`~mpc_needle.sim.renderer.GelRenderer`, the true cameras), then tracks it
(:class:`~mpc_needle.vision.image_tracker.ImageTracker`, the cameras of a simulated lab calibration, the
search region from the caller's prediction).  The tracker's points, their arc lengths and covariances are what
the estimator receives; the plant's truth is used only for the pipeline's own error statistics.

The tracker knows the tissue surface where the lab set-up puts it (the plane z = 0 of the registered world
frame, normal +z), not where the plant has it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, check_range, check_seed
from ..model.tissue_stretch import lateral_basis
from ..vision.camera import default_rig
from ..vision.image_tracker import ImageTracker, ImageTrackerSettings, TrackResult
from .lab_calibration import LabCalibrationSettings, lab_calibration
from .renderer import GelRenderer, RenderSettings, UndrawableNeedle

__all__ = ["ImagingSettings", "ImagePipeline", "StereoFrame", "lateral_tip_errors"]

#: Arc-length step of the plant's needle as drawn, m.
RENDER_STEP_M = 5e-4
#: The lab's tissue surface in the registered world frame: a point on it (m) and its normal into the tissue.
LAB_SURFACE = (np.zeros(3), np.array([0.0, 0.0, 1.0]))


@dataclass(frozen=True)
class ImagingSettings:
    """The image pipeline of a simulation.

    Attributes
    ----------
    render : RenderSettings
        How the phantom looks.
    calibration : LabCalibrationSettings
        The simulated lab calibration.
    tracker : ImageTrackerSettings
        The image tracker.
    calibration_seed : int or None
        Seed of the lab calibration (its board poses and images); None: the run's seed.
    full_frame_every : int
        Every n-th frame is also tracked without its search region, to time the full-frame tracker and count
        how often the region changes the result (0: never).
    """

    render: RenderSettings = field(default_factory=RenderSettings)
    calibration: LabCalibrationSettings = field(default_factory=LabCalibrationSettings)
    tracker: ImageTrackerSettings = field(default_factory=ImageTrackerSettings)
    calibration_seed: int | None = None
    full_frame_every: int = 30

    def __post_init__(self) -> None:
        if self.calibration_seed is not None:
            check_seed(self.calibration_seed, "imaging")
        check_range("full_frame_every", self.full_frame_every, 0, 100000, "imaging", integer=True)


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """One frame of the image pipeline, kept to be drawn (:func:`mpc_needle.plotting.images.plot_stereo_frame`;
    ``track --out`` writes ``stereo_frame.png``).

    Attributes
    ----------
    index : int
        The frame's index in the run.
    front, side : ndarray
        The two rendered 8-bit images.
    result : TrackResult
        What the tracker made of them (search regions, detections, 3-D needle).
    predicted_m : ndarray, shape (m, 3), or None
        The model's predicted needle that set the regions, world, m.
    rig : StereoRig
        The calibrated cameras (the tracker's), to reproject into the images.
    """

    index: int
    front: np.ndarray
    side: np.ndarray
    result: TrackResult
    predicted_m: np.ndarray | None
    rig: object


def lateral_tip_errors(misses_m: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, float | None]:
    """The tracked tip's errors across the insertion axis, and their systematic part.

    Parameters
    ----------
    misses_m : ndarray, shape (k, 3)
        Tracked minus true tip, one row per frame, m.
    normal : ndarray, shape (3,)
        Unit surface normal (the insertion axis at rest).

    Returns
    -------
    lengths : ndarray, shape (k,)
        Length of each miss's part perpendicular to ``normal``, m.
    bias : float or None
        Length of the mean of those parts, m (None without frames): the error that no averaging of frames
        removes (the specular streak on the needle and the calibration shift the detected centreline the same
        way in every frame).  A controller that puts the tracked tip on a target leaves the true tip about this
        far from it on average; less only where other errors cancel it.
    """
    across = np.asarray(misses_m, float).reshape(-1, 3) @ lateral_basis(normal).T  # (k, 2)
    return np.linalg.norm(across, axis=1), (float(np.linalg.norm(across.mean(axis=0))) if len(across) else None)


def _median_p95(values: list[float]) -> dict:
    """Median and 95th percentile; None for each if nothing was measured (JSON null, never NaN)."""
    if not values:
        return {"median": None, "p95": None}
    a = np.asarray(values, float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


class ImagePipeline:
    """Renders and tracks the plant, frame by frame.

    In a dropout (``blind``) no images are taken; the frames it then takes until the needle is tracked again
    are counted (``refound_frames``).

    Parameters
    ----------
    settings : ImagingSettings
    seed : int
        The run's seed (the renderer's texture and noise; the calibration unless ``calibration_seed``).
    needle_length_m, needle_diameter_m : float
        The needle's length and outer diameter, m (known to the tracker as to a lab).
    surface_point_m, surface_normal : array_like, shape (3,)
        The plant's tissue surface at rest (where the renderer draws the gel).
    """

    def __init__(self, settings: ImagingSettings, seed: int, *, needle_length_m: float, needle_diameter_m: float,
                 surface_point_m, surface_normal) -> None:
        self.settings = s = settings
        self.true_rig = default_rig()
        self.renderer = GelRenderer(self.true_rig, seed, s.render, surface_point_m=surface_point_m,
                                    surface_normal=surface_normal)
        self.calibration = lab_calibration(self.true_rig, seed if s.calibration_seed is None else s.calibration_seed,
                                           s.calibration)
        self.tracker = ImageTracker(self.calibration.rig, needle_length_m, *LAB_SURFACE, s.tracker)
        self.diameter_m = float(needle_diameter_m)
        self.length_m = float(needle_length_m)
        n = np.asarray(surface_normal, float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not np.linalg.norm(n) > 0.0:
            raise ParameterError("surface_normal", surface_normal, "a non-zero finite 3-vector", "image pipeline")
        self._normal = n / np.linalg.norm(n)
        self._frames = 0
        self._found = 0
        self._fallbacks = 0
        self._undrawable = 0
        self._tip_err: list[float] = []
        self._tip_lateral: list[np.ndarray] = []  # tracked minus true tip (3,), m
        self._point_err: list[float] = []
        self._searched: list[float] = []
        self._frame_ms: list[float] = []
        self._full_ms: list[float] = []
        self.last: TrackResult | None = None
        self.last_images: tuple[np.ndarray, np.ndarray] | None = None
        self.keep_frame: int | None = None  # the index of the frame to keep as :attr:`kept`
        self.kept: StereoFrame | None = None
        self.keep_every: int = 0  # also keep every n-th frame in :attr:`kept_frames` (0: none), for animations
        self.kept_frames: list[StereoFrame] = []
        self._blind = False
        self._since_blind: int | None = None  # frames taken since the last dropout ended, until found
        self._refound: list[int] = []

    def render(self, phantom) -> tuple[np.ndarray, np.ndarray]:
        """The front and side images of the phantom's needle (the simulation's cost, not a tracker's)."""
        s = np.linspace(0.0, self.length_m, int(round(self.length_m / RENDER_STEP_M)) + 1)
        return self.renderer.render(phantom.model.points(s), self.diameter_m)

    def film(self, phantom, prediction: tuple[np.ndarray, np.ndarray] | None = None):
        """Render the phantom and track it: (front, side images, TrackResult, render + track time in s)."""
        t0 = time.perf_counter()
        front, side = self.render(phantom)
        res = self.tracker.track(front, side, prediction)
        return front, side, res, time.perf_counter() - t0

    #: :class:`~mpc_needle.sim.camera_feed.CameraFeed` passes predictions and dropouts to trackers that film.
    films_images = True

    def step(self, phantom, rng: np.random.Generator | None = None,
             prediction: tuple[np.ndarray, np.ndarray] | None = None,
             blind: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Film the phantom: the tracked points (k, 3), m, tip first, and their arc lengths (k,), m; none if the
        needle was not found, or ``blind`` (a dropout: no images).  ``rng`` is unused (the renderer has its own
        streams)."""
        if blind:
            self._blind = True
            return np.zeros((0, 3)), np.zeros(0)
        if self._blind:
            self._blind, self._since_blind = False, 0
        try:
            front, side, res, seconds = self.film(phantom, prediction)
        except UndrawableNeedle:
            # a needle bent or tilted beyond what the renderer draws (the robot's pose, not the images, is then
            # the problem): the frame is not taken, and the run goes on without it (counted in the summary)
            self._undrawable += 1
            self._frames += 1
            return np.zeros((0, 3)), np.zeros(0)
        self.last, self.last_images = res, (front, side)
        every = self.keep_every
        if self.keep_frame == self._frames or (every and self._frames % every == 0):
            frame = StereoFrame(self._frames, front, side, res, None if prediction is None else prediction[0],
                                self.calibration.rig)
            if self.keep_frame == self._frames:
                self.kept = frame
            if every and self._frames % every == 0:
                self.kept_frames.append(frame)
        self._frames += 1
        self._fallbacks += res.fallbacks
        self._frame_ms.append(1e3 * seconds)
        self._searched.append(res.searched_fraction)
        every = self.settings.full_frame_every
        if every and prediction is not None and (self._frames - 1) % every == 0:  # frames 1, 1 + n, ...
            t0 = time.perf_counter()
            self.tracker.track(front, side, None)
            self._full_ms.append(1e3 * (time.perf_counter() - t0) + (self._frame_ms[-1] - res.ms))
        n = res.needle
        if self._since_blind is not None:
            self._since_blind += 1
        if n is None or len(n.points_m) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        if self._since_blind is not None:
            self._refound.append(self._since_blind)
            self._since_blind = None
        self._found += 1
        m = phantom.model
        miss = n.tip_m - m.state.tip
        self._tip_err.append(float(np.linalg.norm(miss)))
        self._tip_lateral.append(miss)
        truth = m.points(n.arc_lengths_m)
        self._point_err.extend(np.linalg.norm(n.points_m - truth, axis=1).tolist())
        return n.points_m, n.arc_lengths_m

    def summary(self) -> dict:
        """The ``"tracker"`` object of ``track --json``: errors against the plant's truth (mm), detection rate
        (of the frames taken), the frames the renderer could not draw (a needle tilted beyond 60° in the image:
        no image, no points), fallbacks, searched fraction, times (ms), the calibration's RMS reprojection error
        (px), and per dropout the frames taken after it until the needle was tracked (1: at once).  What was not
        measured is None: the full-frame times without a prediction to compare with (no UKF), for instance.

        ``tip_lateral_error_mm`` and ``tip_lateral_bias_mm``: :func:`lateral_tip_errors` over all the run's
        frames, across the insertion axis (the plane the targeting error is measured in)."""
        mm = lambda v: [1e3 * x for x in v]  # noqa: E731
        lateral, bias = lateral_tip_errors(np.asarray(self._tip_lateral, float).reshape(-1, 3), self._normal)
        return {"kind": "images",
                "tip_error_mm": _median_p95(mm(self._tip_err)),
                "tip_lateral_error_mm": _median_p95(mm(lateral.tolist())),
                "tip_lateral_bias_mm": None if bias is None else 1e3 * bias,
                "point_error_mm": _median_p95(mm(self._point_err)),
                "detection_rate": self._found / self._frames if self._frames else None,
                "undrawable_frames": int(self._undrawable),
                "full_frame_fallbacks": int(self._fallbacks),
                "roi_area_fraction": float(np.median(self._searched)) if self._searched else None,
                "frame_ms": _median_p95(self._frame_ms),
                "full_frame_ms": _median_p95(self._full_ms),
                "calibration_rms_px": float(self.calibration.rms_px),
                "refound_after_dropout_frames": [int(x) for x in self._refound]}
