"""Stand-ins for the plant that the simulated probe images: a straight needle, placed and moved at will."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mpc_needle.sim.ultrasound_probe import UltrasoundProbe
from mpc_needle.sim.ultrasound_settings import DistractorSettings, UltrasoundSettings

NO_DISTRACTORS = DistractorSettings(vessels=0, interfaces=0, lines=0)
#: The surface of the stand-in tissue: z = 0, normal +z (as the phantom's).
SURFACE = (np.zeros(3), np.array([0.0, 0.0, 1.0]))


class StraightNeedle:
    """A straight needle of length L from ``tip - inserted * direction`` to ``tip`` (all in the tissue), with the
    attributes the probe reads from a :class:`~mpc_needle.sim.phantom.Phantom`."""

    def __init__(self, tip, direction=(0.0, 0.0, 1.0), inserted_m: float = 0.08, length_m: float = 0.126) -> None:
        self.tip = np.asarray(tip, float)
        self.direction = np.asarray(direction, float) / np.linalg.norm(direction)
        self.offset = np.zeros(3)
        L = length_m
        state = SimpleNamespace(inserted_length_m=inserted_m)
        self.model = SimpleNamespace(needle=SimpleNamespace(length_m=L), state=state, points=self.points)

    def points(self, arcs) -> np.ndarray:
        L = self.model.needle.length_m
        return self.tip + np.outer(np.asarray(arcs, float) - L, self.direction)


def probe(seed: int = 0, distractors: DistractorSettings = NO_DISTRACTORS, period_s: float = 1 / 30,
          **settings) -> UltrasoundProbe:
    """A probe of the default geometry (``settings`` override :class:`UltrasoundSettings`' fields)."""
    s = UltrasoundSettings(distractors=distractors, **settings)
    return UltrasoundProbe(s, seed, period_s=period_s, surface_point_m=SURFACE[0], surface_normal=SURFACE[1],
                           needle_diameter_m=7e-4)


def amplitude(gray: np.ndarray, dynamic_range_db: float = 50.0) -> np.ndarray:
    """Echo amplitude (relative to the display's top) of log-compressed 8-bit voxels."""
    return 10.0 ** ((np.asarray(gray, float) / 255.0 * dynamic_range_db - dynamic_range_db) / 20.0)
