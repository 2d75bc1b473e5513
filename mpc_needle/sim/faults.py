"""Faults injected into tracked camera frames, to test that estimation degrades safely.

Every fault is off by default.  A :class:`TrackingFaults` describes what goes
wrong; :class:`FaultInjector` applies it frame by frame with its own random
stream, so the clean measurement of a seeded run is the same with or without
faults.  The faults, in the order they are applied to a frame:

* **dropout**: the tracker loses the needle; the frame has no points.
  Dropouts last ``dropout_s`` and start every ``dropout_every_s``.
* **outlier burst**: during bursts (``outlier_burst_s`` every
  ``outlier_every_s``) a fraction ``outlier_fraction`` of the points of each
  frame is displaced by ``outlier_distance_m`` (uniform between the two
  bounds) in a uniformly random direction.
* **non-finite**: in a fraction ``nonfinite_fraction`` of the frames one
  coordinate of one point is NaN, +inf or -inf.
* **spurious points**: in a fraction ``spurious_fraction`` of the frames two
  false detections are appended: one beyond the tip (arc length
  L + 2–10 mm, on the tip's tangent) and one outside the tissue (with the arc
  length of a tracked point, 5–20 mm above the tissue surface).
* **latency**: each frame reaches the estimator ``latency_s`` (uniform
  between the two bounds) after its capture, so that frames may also arrive
  out of order.  The frame keeps its capture time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError, check_range
from .frames import Frame
from .random_streams import stream

__all__ = ["FAULT_PRESETS", "TrackingFaults", "FaultInjector", "faults_from_names"]


@dataclass(frozen=True)
class TrackingFaults:
    """What goes wrong with the tracked frames (SI units; all off by default).

    Attributes
    ----------
    dropout_every_s, dropout_s : float
        A dropout of ``dropout_s`` seconds starts every ``dropout_every_s``
        seconds, the first at ``dropout_every_s`` (0: no dropouts).
    outlier_every_s, outlier_burst_s : float
        An outlier burst of ``outlier_burst_s`` seconds starts every
        ``outlier_every_s`` seconds, the first at ``outlier_every_s`` (0: none).
    outlier_fraction : float
        Fraction of the points of a frame displaced during a burst, in (0, 1].
    outlier_distance_m : (float, float)
        Range of the displacement of an outlier, m.
    nonfinite_fraction : float
        Fraction of frames with one NaN or ±inf coordinate, in [0, 1].
    spurious_fraction : float
        Fraction of frames with a point beyond the tip and one outside the tissue, in [0, 1].
    latency_s : (float, float)
        Range of the delay between capture and arrival, s, within [0, 1].
    """

    dropout_every_s: float = 0.0
    dropout_s: float = 0.0
    outlier_every_s: float = 0.0
    outlier_burst_s: float = 0.0
    outlier_fraction: float = 0.2
    outlier_distance_m: tuple[float, float] = (0.01, 0.05)
    nonfinite_fraction: float = 0.0
    spurious_fraction: float = 0.0
    latency_s: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        src = "faults"
        for every, length, name in ((self.dropout_every_s, self.dropout_s, "dropout"),
                                    (self.outlier_every_s, self.outlier_burst_s, "outlier_burst")):
            for field_name, v in ((f"{name.split('_')[0]}_every_s", every), (f"{name}_s", length)):
                check_range(field_name, v, 0.0, None, src, unit="s")
            if every > 0:
                check_range(f"{name}_s", length, 0.0, every, src, unit=f"s (less than the period, {every:g} s)",
                            high_open=True)
        check_range("outlier_fraction", self.outlier_fraction, 0.0, 1.0, src, low_open=True)
        for name in ("nonfinite_fraction", "spurious_fraction"):
            check_range(name, getattr(self, name), 0.0, 1.0, src)
        lo, hi = self._pair("outlier_distance_m")
        if not 0 < lo <= hi <= 0.5:
            raise ParameterError("outlier_distance_m", self.outlier_distance_m, "0 < low <= high <= 0.5 m", src)
        lo, hi = self._pair("latency_s")
        if not 0 <= lo <= hi <= 1.0:
            raise ParameterError("latency_s", self.latency_s, "0 <= low <= high <= 1 s", src)

    def _pair(self, name: str) -> tuple[float, float]:
        v = getattr(self, name)
        try:
            lo, hi = (float(x) for x in v)
        except (TypeError, ValueError):
            raise ParameterError(name, v, "a (low, high) pair", "faults") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ParameterError(name, v, "finite bounds", "faults")
        return lo, hi

    @property
    def active(self) -> bool:
        """True if any fault is switched on."""
        return (self.dropout_every_s > 0 and self.dropout_s > 0) \
            or (self.outlier_every_s > 0 and self.outlier_burst_s > 0) \
            or self.nonfinite_fraction > 0 or self.spurious_fraction > 0 or self.latency_s[1] > 0

    @property
    def max_latency_s(self) -> float:
        """Longest delay between capture and arrival, s."""
        return float(self.latency_s[1])

    def in_dropout(self, t_s: float) -> bool:
        """True if the tracker has lost the needle at time ``t_s`` (s)."""
        return _in_window(t_s, self.dropout_every_s, self.dropout_s)

    def in_outlier_burst(self, t_s: float) -> bool:
        """True if frames captured at ``t_s`` (s) carry an outlier burst."""
        return _in_window(t_s, self.outlier_every_s, self.outlier_burst_s)


def _in_window(t: float, every: float, length: float) -> bool:
    if every <= 0 or length <= 0 or t < every:
        return False
    return (t % every) < length


#: Named fault sets of ``mpc-needle track --faults`` (combined with commas).
FAULT_PRESETS: dict[str, dict] = {
    "dropouts": {"dropout_every_s": 8.0, "dropout_s": 5.0},
    "outliers": {"outlier_every_s": 3.0, "outlier_burst_s": 1.0, "outlier_fraction": 0.2,
                 "outlier_distance_m": (0.01, 0.05)},
    "nonfinite": {"nonfinite_fraction": 0.1},
    "spurious": {"spurious_fraction": 0.2},
    "latency": {"latency_s": (0.1, 0.3)},
}


def faults_from_names(names: str) -> TrackingFaults:
    """Fault settings from a comma-separated list of :data:`FAULT_PRESETS` names (``"all"`` for every one)."""
    keys = [n.strip() for n in names.split(",") if n.strip()]
    if keys == ["all"]:
        keys = list(FAULT_PRESETS)
    merged: dict = {}
    for key in keys:
        if key == "none":
            continue
        if key not in FAULT_PRESETS:
            raise ParameterError("faults", key,
                                 "comma-separated names among " + ", ".join([*FAULT_PRESETS, "all", "none"]))
        merged.update(FAULT_PRESETS[key])
    return TrackingFaults(**merged)


class FaultInjector:
    """Applies :class:`TrackingFaults` to frames, with its own seeded random stream.

    Parameters
    ----------
    faults : TrackingFaults
    seed : int
        Seed of the fault stream (kept apart from the plant and camera streams).
    needle_length_m : float
        L, for the false detections beyond the tip, m.
    surface_point_m, surface_normal : ndarray, shape (3,)
        The tissue surface at rest (the normal points into the tissue), for the
        false detections outside the tissue.
    """

    def __init__(self, faults: TrackingFaults, seed: int, needle_length_m: float,
                 surface_point_m: np.ndarray, surface_normal: np.ndarray) -> None:
        self.faults = faults
        self.rng = stream("faults", seed)
        self.length_m = float(needle_length_m)
        self.surface_point = np.asarray(surface_point_m, float)
        n = np.asarray(surface_normal, float)
        self.normal = n / np.linalg.norm(n)

    def apply(self, capture_s: float, points_m: np.ndarray, arc_lengths_m: np.ndarray) -> Frame:
        """The frame captured at ``capture_s`` (s) with points (k, 3) m, tip first, as delivered."""
        f, rng = self.faults, self.rng
        pts = np.array(points_m, float).reshape(-1, 3)
        arcs = np.array(arc_lengths_m, float).ravel()
        # draw every random number every frame, so one fault does not shift another's stream
        latency = rng.uniform(*f.latency_s) if f.latency_s[1] > 0 else 0.0
        u_nonfinite, u_spurious = rng.random(2)
        k = len(pts)
        burst_mask = rng.random(k) < f.outlier_fraction
        directions = rng.normal(size=(k, 3))
        distances = rng.uniform(*f.outlier_distance_m, size=k)
        bad_cell = (int(rng.integers(max(k, 1))), int(rng.integers(3)), float(rng.choice([np.nan, np.inf, -np.inf])))
        beyond, above = rng.uniform(0.002, 0.010), rng.uniform(0.005, 0.020)
        forced = int(rng.integers(max(k, 1)))  # the outlier of a burst frame whose draw chose none
        if f.in_dropout(capture_s):
            return Frame(capture_s, capture_s + latency, np.zeros((0, 3)), np.zeros(0))
        if f.in_outlier_burst(capture_s) and k:
            if not burst_mask.any():
                burst_mask[forced] = True
            d = directions[burst_mask]
            pts[burst_mask] += d / np.linalg.norm(d, axis=1)[:, None] * distances[burst_mask, None]
        if k >= 2 and u_spurious < f.spurious_fraction:
            tangent = pts[0] - pts[1]
            tangent /= np.linalg.norm(tangent) if np.linalg.norm(tangent) > 0 else 1.0
            tip_ghost = pts[0] + beyond * tangent
            # a point of the inserted needle reported 5-20 mm above the tissue surface
            depth = float(self.normal @ (pts[-1] - self.surface_point))
            air_ghost = pts[-1] - (depth + above) * self.normal
            pts = np.vstack([pts, tip_ghost, air_ghost])
            arcs = np.r_[arcs, self.length_m + beyond, arcs[-1]]
        if k and u_nonfinite < f.nonfinite_fraction:
            pts[bad_cell[0], bad_cell[1]] = bad_cell[2]
        return Frame(capture_s, capture_s + latency, pts, arcs)
