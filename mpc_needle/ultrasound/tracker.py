"""Tracking the needle from volume to volume: the search region from the model, the detector, and a gate.

:class:`VolumeTracker` is what a lab runs on each volume, simulated (:mod:`mpc_needle.sim.ultrasound_feed`) or
recorded (``mpc-needle track --ultrasound DIR``):

* It searches once the model has :data:`MIN_VISIBLE_M` of the needle in the tissue (a shorter needle's echo
  is easily taken for another bright structure), in the region around the model's predicted needle
  (:func:`~mpc_needle.ultrasound.region.search_tube`), or over the whole volume without a prediction.
* After each volume in which it found nothing, the region's margin grows by its own size again, up to
  ``max_margin_m``: the search widens until the needle is found again.
* A detected tip farther from the predicted one than the gate :data:`TIP_GATE_CHI2` allows (a squared
  Mahalanobis distance under both covariances and the margin) is not reported: another bright structure
  inside the region.

It knows the needle's length, the robot's insertion axis and the lab's tissue surface, nothing of a truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, check_range
from .detection import DetectorSettings, NeedleDetection, detect_needle
from .region import SearchTube, search_tube
from .volume import Volume

__all__ = ["TrackerSettings", "TrackStep", "VolumeTracker", "MIN_VISIBLE_M", "TIP_GATE_CHI2"]

#: The needle is searched for once the model has this much of it in the tissue, m.
MIN_VISIBLE_M = 0.01
#: A detected tip is reported only within this squared Mahalanobis distance of the predicted one
#: (chi-square with 3 degrees of freedom at 99.9 %).
TIP_GATE_CHI2 = 16.3


@dataclass(frozen=True)
class TrackerSettings:
    """The volume-to-volume tracker.

    Attributes
    ----------
    detector : DetectorSettings
        The needle detector.
    k_sigma : float
        The search region's radius in standard deviations of the prediction.
    margin_m : float
        Added to the region's radius, m: the needle's echo and its motion during a sweep; it grows after
        volumes in which the needle was not found.
    max_margin_m : float
        The largest margin, m.
    """

    detector: DetectorSettings = field(default_factory=DetectorSettings)
    k_sigma: float = 3.0
    margin_m: float = 2e-3
    max_margin_m: float = 0.01

    def __post_init__(self) -> None:
        src = "ultrasound tracker"
        check_range("k_sigma", self.k_sigma, 0.0, 20.0, src)
        check_range("margin_m", self.margin_m, 0.0, 0.05, src, unit="m")
        check_range("max_margin_m", self.max_margin_m, self.margin_m, 0.05, src, unit="m")


@dataclass(frozen=True, eq=False)
class TrackStep:
    """What :meth:`VolumeTracker.track` did with one volume.

    Attributes
    ----------
    detection : NeedleDetection
        What is reported (not found if not searched, or gated).
    tube : SearchTube or None
        The region searched (None: the whole volume, or not searched).
    searched : bool
        False while the model has less than :data:`MIN_VISIBLE_M` of the needle in the tissue.
    gated : bool
        A needle was detected but its tip failed the gate.
    """

    detection: NeedleDetection
    tube: SearchTube | None
    searched: bool
    gated: bool


def _nothing(det: NeedleDetection | None = None) -> NeedleDetection:
    return NeedleDetection(False, np.full(3, np.nan), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3, 3)),
                           0 if det is None else det.inliers, 0 if det is None else det.candidates,
                           0.0 if det is None else det.searched_fraction, 0.0 if det is None else det.ms)


class VolumeTracker:
    """Tracks the needle through a sequence of volumes.

    Parameters
    ----------
    settings : TrackerSettings
    needle_length_m : float
        L, m.
    insertion_axis : array_like, shape (3,)
        The robot's insertion direction (the whole-volume search's expected axis).
    surface_point_m, surface_normal : array_like, shape (3,)
        The tissue surface as the lab has it registered, normal into the tissue.
    rng : numpy.random.Generator
        RANSAC's samples.
    """

    def __init__(self, settings: TrackerSettings, needle_length_m: float, insertion_axis, surface_point_m,
                 surface_normal, rng: np.random.Generator) -> None:
        self.settings = settings
        self.length_m = float(needle_length_m)
        self.axis = np.asarray(insertion_axis, float)
        n = np.asarray(surface_normal, float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not np.linalg.norm(n) > 0:
            raise ParameterError("surface_normal", surface_normal, "a non-zero finite 3-vector", "ultrasound tracker")
        self.surface = (np.asarray(surface_point_m, float), n / np.linalg.norm(n))
        self.rng = rng
        self.misses = 0  # volumes searched in a row without the needle
        self.gated = 0

    @property
    def margin_m(self) -> float:
        """The region's margin now, m."""
        s = self.settings
        return min(s.margin_m * (1 + self.misses), s.max_margin_m)

    def inside_m(self, mean_points_m: np.ndarray) -> float:
        """Length of the predicted needle ``mean_points_m`` (m, 3) below the tissue surface, m."""
        p, n = self.surface
        pts = np.asarray(mean_points_m, float)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        d = (pts - p) @ n  # depth below the surface
        a, b = d[:-1], d[1:]
        # the share of each segment below the surface (a crossing one: up to the crossing)
        share = np.where((a > 0) & (b > 0), 1.0, np.where((a > 0) ^ (b > 0),
                                                           np.maximum(a, b) / np.maximum(np.abs(a - b), 1e-15), 0.0))
        return float(np.sum(seg * share))

    def track(self, volume: Volume, prediction: tuple[np.ndarray, np.ndarray] | None) -> TrackStep:
        """Detect the needle in ``volume`` around ``prediction`` (the predicted needle points, base side to tip,
        and their covariances, m and m²; None: the whole volume)."""
        s = self.settings
        if prediction is not None and self.inside_m(np.asarray(prediction[0], float)) < MIN_VISIBLE_M:
            return TrackStep(_nothing(), None, False, False)
        margin = self.margin_m
        tube = None
        axis = self.axis
        if prediction is not None:
            mean, cov = prediction
            tube = search_tube(volume, mean, cov, k_sigma=s.k_sigma, margin_m=margin)
            axis = mean[-1] - mean[0]
        det = detect_needle(volume, self.length_m, axis, tube, s.detector, self.rng)
        gated = det.found and prediction is not None and not self.consistent(det, prediction, margin)
        if gated:
            self.gated += 1
            det = _nothing(det)
        if prediction is not None:
            self.misses = 0 if det.found else self.misses + 1
        return TrackStep(det, tube, True, gated)

    def detect_whole(self, volume: Volume) -> NeedleDetection:
        """The baseline: the detector on the whole volume, without a prediction, region or gate."""
        return detect_needle(volume, self.length_m, self.axis, None, self.settings.detector, self.rng)

    @staticmethod
    def consistent(det: NeedleDetection, prediction, margin_m: float) -> bool:
        """Whether the detected tip passes the gate: its squared Mahalanobis distance from the predicted tip under
        the sum of both covariances and the margin (as a standard deviation across, for the motion during a
        sweep, and as one along the needle, for the insertion between the sweep's middle and the prediction's
        time) is at most :data:`TIP_GATE_CHI2`."""
        mean, cov = prediction
        t = mean[-1] - mean[-2]
        t = t / max(np.linalg.norm(t), 1e-12)
        S = cov[-1] + det.covariances_m2[0] + (margin_m / 2.0) ** 2 * np.eye(3) + margin_m ** 2 * np.outer(t, t)
        r = det.tip_m - mean[-1]
        return float(r @ np.linalg.solve(S, r)) <= TIP_GATE_CHI2
