"""Simulated needle tracking by two orthogonal calibrated cameras (paper Section III-B).

The front camera looks along world x and sees (y, z); the side camera looks
along world y and sees (x, z).  Both are calibrated orthographic views in
metres with Gaussian image noise, so the triangulated point has the image
noise on x and y and, averaged over the two views, 1/√2 of it on z.

The tracker returns points on the inserted part of the needle spaced by
``spacing_m`` from the tip (tip included), with their arc lengths from the
base; it knows which points are visible, not the needle model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import check_range

#: The trackers of the simulations: these points with Gaussian noise, rendered images
#: (:mod:`mpc_needle.sim.image_pipeline`), or simulated 3-D ultrasound volumes (:mod:`mpc_needle.sim.ultrasound_feed`).
TRACKER_KINDS = ("points", "images", "ultrasound")


@dataclass(frozen=True)
class StereoTracker:
    """Two orthogonal cameras tracking points along the inserted needle.

    Attributes
    ----------
    noise_std_m : float
        Standard deviation of the image noise per image coordinate, m
        (paper: about 0.25 mm in each direction).
    spacing_m : float
        Distance between tracked points along the needle, m (paper: 5 mm).
    """

    noise_std_m: float = 2.5e-4
    spacing_m: float = 5e-3

    def __post_init__(self) -> None:
        check_range("noise_std_m", self.noise_std_m, 0.0, 0.01, "tracker", unit="m")
        check_range("spacing_m", self.spacing_m, 1e-4, 0.05, "tracker", unit="m")

    def arc_lengths(self, length_m: float, free_length_m: float) -> np.ndarray:
        """Arc lengths from the base (m) of the tracked points: every ``spacing_m`` from the tip, inserted part only.

        Ordered from the tip backwards (the first is the tip, s = L).
        """
        inserted = max(length_m - free_length_m, 0.0)
        count = int(math.floor(inserted / self.spacing_m + 1e-9)) + 1
        return length_m - self.spacing_m * np.arange(count)

    def step(self, phantom, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Film the phantom's needle: measured points (k, 3), m, tip first, and their arc lengths, m."""
        m = phantom.model
        arcs = self.arc_lengths(m.needle.length_m, m.state.free_length_m)
        return self.observe(m.points(arcs), rng), arcs

    def observe(self, true_points_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Triangulated measurement of ``true_points_m`` (k, 3), m: front view (y, z), side view (x, z)."""
        p = np.asarray(true_points_m, float).reshape(-1, 3)
        front = p[:, [1, 2]] + rng.normal(0.0, self.noise_std_m, (len(p), 2))
        side = p[:, [0, 2]] + rng.normal(0.0, self.noise_std_m, (len(p), 2))
        return np.column_stack([side[:, 0], front[:, 0], 0.5 * (front[:, 1] + side[:, 1])])
