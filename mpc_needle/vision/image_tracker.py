"""The image tracker: a stereo frame in, needle points with arc lengths and covariances out.

Per frame:

1. the search region of each image from the model's prediction (:func:`~mpc_needle.vision.search_region.search_band`),
   or the whole image when there is no prediction;
2. the needle's centreline and tip in each (:mod:`~mpc_needle.vision.needle_detector`); if it is not found in
   the region, a full-frame detection, counted as a fallback;
3. the 3-D needle (:func:`~mpc_needle.vision.stereo_needle.reconstruct_needle`): points every 5 mm of arc
   length from the tracked tip, their arc lengths from the known needle length, their covariances.

It knows the calibrated cameras, the needle's length and diameter, and the tissue surface, nothing of the
plant.  The time each step takes is measured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import check_range
from .camera import StereoRig
from .needle_detector import Detection, DetectorSettings, SearchBand, detect_full_frame, detect_in_band
from .search_region import search_band
from .stereo_needle import TrackedNeedle, reconstruct_needle

__all__ = ["ImageTrackerSettings", "ImageTracker", "TrackResult"]


@dataclass(frozen=True)
class ImageTrackerSettings:
    """Settings of the image tracker.

    Attributes
    ----------
    spacing_m : float
        Arc length between tracked points, m (paper: 5 mm).
    k_sigma : float
        Half width of the search region in standard deviations of the prediction.
    margin_px : float
        Margin of the search region for the needle's width and the detector's window, px.
    pixel_std_px : float
        Standard deviation of a centreline pixel, for the points' covariance, px.
    tip_std_m : float
        Standard deviation of the tracked tip along the needle, m.
    detector : DetectorSettings
    """

    spacing_m: float = 5e-3
    k_sigma: float = 3.0
    margin_px: float = 4.0
    pixel_std_px: float = 0.2
    tip_std_m: float = 1e-4
    detector: DetectorSettings = field(default_factory=DetectorSettings)

    def __post_init__(self) -> None:
        src = "image tracker"
        check_range("spacing_m", self.spacing_m, 1e-4, 0.05, src, unit="m")
        check_range("k_sigma", self.k_sigma, 0.5, 20.0, src)
        check_range("margin_px", self.margin_px, 0.0, 200.0, src, unit="px")
        check_range("pixel_std_px", self.pixel_std_px, 0.01, 10.0, src, unit="px")
        check_range("tip_std_m", self.tip_std_m, 0.0, 0.01, src, unit="m")


@dataclass(frozen=True, eq=False)
class TrackResult:
    """What the tracker made of one stereo frame.

    Attributes
    ----------
    needle : TrackedNeedle or None
        The tracked needle (None: not found in both images).
    detections : tuple of (Detection or None)
        Front and side.
    bands : tuple of (SearchBand or None)
        The search regions used (None: full frame).
    fallbacks : int
        Images of this frame searched in full after the region failed (0-2).
    searched_fraction : float
        Fraction of the two images' pixels examined first (the regions, or the whole images).
    ms : float
        Processing time of the frame (regions, detection, reconstruction), ms.
    """

    needle: TrackedNeedle | None
    detections: tuple[Detection | None, Detection | None]
    bands: tuple[SearchBand | None, SearchBand | None]
    fallbacks: int
    searched_fraction: float
    ms: float


class ImageTracker:
    """Tracks the needle in stereo frames with the calibrated rig.

    Parameters
    ----------
    rig : StereoRig
        The calibrated cameras (never the true ones).
    needle_length_m : float
        The needle's length, m.
    surface_point_m, surface_normal : array_like, shape (3,)
        The tissue surface in the calibrated world frame.
    settings : ImageTrackerSettings, optional
    """

    def __init__(self, rig: StereoRig, needle_length_m: float, surface_point_m, surface_normal,
                 settings: ImageTrackerSettings | None = None) -> None:
        check_range("needle_length_m", needle_length_m, 1e-3, 2.0, "image tracker", unit="m")
        self.rig = rig
        self.length_m = float(needle_length_m)
        self.surface_point = np.asarray(surface_point_m, float)
        self.surface_normal = np.asarray(surface_normal, float)
        self.settings = settings or ImageTrackerSettings()

    def bands(self, mean_points_m: np.ndarray, covariances_m2: np.ndarray) -> tuple[SearchBand, SearchBand]:
        """The search regions of the two images for a predicted needle (points base side to tip, covariances)."""
        s = self.settings
        return tuple(search_band(c, mean_points_m, covariances_m2, k_sigma=s.k_sigma, margin_px=s.margin_px)
                     for c in self.rig.cameras)

    def track(self, front: np.ndarray, side: np.ndarray,
              prediction: tuple[np.ndarray, np.ndarray] | None = None) -> TrackResult:
        """Track one stereo frame.

        Parameters
        ----------
        front, side : ndarray
            The two 8-bit grey images.
        prediction : (ndarray, ndarray), optional
            The predicted needle: points (m, 3) from the base side to the tip and their covariances (m, 3, 3),
            world, m and m².  None: search the whole images.
        """
        t0 = time.perf_counter()
        s = self.settings
        bands = self.bands(*prediction) if prediction is not None else (None, None)
        dets, fallbacks, searched = [], 0, 0
        for img, band in zip((front, side), bands):
            det = detect_in_band(img, band, s.detector) if band is not None else None
            if band is not None:
                searched += band.area_px(img.shape[1], img.shape[0])
            else:
                searched += img.size
            if det is None:
                if band is not None:
                    fallbacks += 1
                det = detect_full_frame(img, s.detector)
            dets.append(det)
        needle = None
        if dets[0] is not None and dets[1] is not None:
            needle = reconstruct_needle(self.rig, dets[0], dets[1], self.length_m, self.surface_point,
                                        self.surface_normal, s.spacing_m, s.pixel_std_px, s.tip_std_m)
        total = front.size + side.size
        return TrackResult(needle, (dets[0], dets[1]), bands, fallbacks, searched / total,
                           1e3 * (time.perf_counter() - t0))
