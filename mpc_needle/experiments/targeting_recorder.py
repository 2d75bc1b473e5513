"""The series of a targeting run, one entry per control period (the recorder of its :class:`ClosedLoop`)."""

from __future__ import annotations

import numpy as np

from ..control.safety_guard import StretchGuard
from ..model.needle_model import NeedleModel
from ..model.tissue_stretch import max_lateral_stretch
from .closed_loop import ClosedLoop, ControlStep, Recorder
from .series_buffer import SeriesBuffer

__all__ = ["SERIES", "TargetingRecorder", "axis_distance", "measured_direction", "DIRECTION_FIT_LENGTH_M",
           "CUT_PATH_EVERY", "NEEDLE_POINTS"]

#: The phantom's cut path is saved every this many control periods (for animations).
CUT_PATH_EVERY = 10
#: Arc lengths at which the phantom's needle is saved each period (for animations).
NEEDLE_POINTS = 40

#: Every series of :attr:`TargetingResult.series <mpc_needle.experiments.targeting_result.TargetingResult.series>`.
SERIES = ("times_s", "base_positions_m", "base_velocity", "command", "true_tips_m", "model_tips_m",
          "measured_tips_m", "true_offsets_m", "estimated_offsets_m", "axis_distance_measured_m",
          "axis_distance_model_m", "depth_m", "stretch_m", "model_stretch_m", "model_stretch_moved_m",
          "stretch_lookahead_m", "stretch_limited", "stretch_bound_active", "controller_ms", "qp_iterations",
          "qp_solve_ms", "needle_points_m", "obstacle_clearance_m", "true_targets_m")

#: Spacing of the needle points whose distance to the obstacle is measured, m.
CLEARANCE_STEP_M = 5e-4


def axis_distance(tip: np.ndarray, direction: np.ndarray, target: np.ndarray) -> float:
    """Distance (m) from ``target`` to the line through ``tip`` along ``direction`` (paper Fig. 5)."""
    d = direction / np.linalg.norm(direction)
    r = target - tip
    return float(np.linalg.norm(r - (r @ d) * d))


#: Length of tracked needle behind the tip over which :func:`measured_direction` fits its line, m.
DIRECTION_FIT_LENGTH_M = 0.0225


def measured_direction(points: np.ndarray, fallback: np.ndarray,
                       length_m: float = DIRECTION_FIT_LENGTH_M) -> np.ndarray:
    """Tip direction as a needle tracker gives it: the least-squares line through the tracked points within
    ``length_m`` (along the tracked needle) of the tip, pointing toward the tip.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Tracked needle points, m, tip first, ordered along the needle.
    fallback : ndarray, shape (3,)
        The direction where fewer than 3 points lie within ``length_m`` (the needle's first centimetres, where
        the shaft's axis from the robot's odometry is the better estimate).
    length_m : float
        Fitted length, m (22.5 mm: five points 5 mm apart, the fifth 20 mm back with room for the tracker's
        spacing; they average the noise of the points, and the needle's bend over that length turns the line by
        about 10 mm / ρ for a bend radius ρ).

    Returns
    -------
    ndarray, shape (3,)
        A unit vector (``fallback`` as given where it is used).

    Notes
    -----
    Paper Fig. 5's measured axis distance extrapolates this line to the target, 6-8 cm ahead at the start: a
    line through the tip's nearest points alone turns the tracker's noise into spikes of centimetres there.
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    along = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    near = pts[along <= length_m]
    if len(near) < 3:
        return fallback
    c = near.mean(axis=0)
    _, _, vt = np.linalg.svd(near - c)
    d = vt[0]
    return d if d @ (near[0] - near[-1]) > 0 else -d


class TargetingRecorder(Recorder):
    """Owns the series of a targeting run (see :data:`SERIES`) and the statuses of its steps.

    Parameters
    ----------
    guard : StretchGuard
        Measures the model's stretch (what the guard bounds).
    target_m : ndarray, shape (3,)
        The target, m.
    surface_point, surface_normal : ndarray, shape (3,)
        The tissue surface at rest; depths are measured from it along the normal, m.
    obstacle : (ndarray, float), optional
        Centre at rest (m, world; it moves with the plant's tissue) and radius (m) of a spherical obstacle.  Each
        period records the clearance of the plant's needle from it (``obstacle_clearance_m``): the smallest
        distance from its surface to the needle's surface over the inserted length, sampled every
        :data:`CLEARANCE_STEP_M` and at the tip; +inf without an obstacle or before insertion.
    """

    def __init__(self, guard: StretchGuard, target_m: np.ndarray, surface_point: np.ndarray,
                 surface_normal: np.ndarray, obstacle: tuple[np.ndarray, float] | None = None) -> None:
        self.guard = guard
        self.target_m = np.asarray(target_m, float)
        self.surface_point = np.asarray(surface_point, float)
        self.normal = np.asarray(surface_normal, float)
        #: The series, written in place (:meth:`arrays` returns them).
        self.series = SeriesBuffer(SERIES)
        self.statuses: list[str] = []
        self.cut_paths: list = []
        self._moved: float | None = None
        self._shape_s: np.ndarray | None = None
        self.obstacle = obstacle

    def depth(self, model: NeedleModel) -> float:
        """Depth of the model tip below the surface at rest, m."""
        return self.depth_of(model.state.tip)

    def depth_of(self, point_m: np.ndarray) -> float:
        """Depth of a point below the surface at rest, m."""
        return float(self.normal @ (np.asarray(point_m, float) - self.surface_point))

    def before_frames(self, model: NeedleModel) -> None:
        """The model's stretch after the robot's motion, before the estimator moves its tissue."""
        self._moved = self.guard.stretch(model)

    def record_state(self, loop: ClosedLoop, feed, update) -> None:
        rec, plant, model = self.series, loop.plant, loop.model
        t = loop.time_s
        pst, mst = plant.model.state, model.state
        pts = feed.clean.points_m
        if self._shape_s is None:
            self._shape_s = np.linspace(0.0, plant.needle.length_m, NEEDLE_POINTS)
        rec.append("times_s", t)
        rec.append("base_positions_m", loop.base.position)
        rec.append("base_velocity", loop.base.velocity)
        rec.append("true_tips_m", pst.tip)
        rec.append("model_tips_m", mst.tip)
        if len(pts):
            rec.append("measured_tips_m", pts[0])
        else:  # the tracker lost the needle in this frame: no measurement (NaN, left out of the summaries)
            rec.append("measured_tips_m", np.full(3, np.nan))
        rec.append("true_offsets_m", plant.offset)
        rec.append("estimated_offsets_m", model.tissue_offset)
        target = loop.true_target_m()  # this recorder's target_m, unless the target moves with the tissue
        rec.append("true_targets_m", target)
        rec.append("axis_distance_measured_m",
            axis_distance(pts[0], measured_direction(pts, loop.base.rotation[:, 2]), target) if len(pts) else np.nan)
        rec.append("axis_distance_model_m", axis_distance(mst.tip, mst.tip_direction, target))
        rec.append("depth_m", self.depth(model))
        rec.append("stretch_m", max_lateral_stretch(plant.model))
        rec.append("needle_points_m", plant.model.points(self._shape_s))
        rec.append("obstacle_clearance_m", self._clearance(loop, t))
        if loop.periods % CUT_PATH_EVERY == 0:
            self.cut_paths.append((t, plant.model.cut_path_points()[1]))
        stretch = self.guard.stretch(model, loop.stretch_offset_m)  # what the guard bounds
        rec.append("model_stretch_m", stretch)
        rec.append("model_stretch_moved_m", stretch if self._moved is None else self._moved)
        self._moved = None

    def _clearance(self, loop: ClosedLoop, t: float) -> float:
        """Clearance of the plant's inserted needle from the obstacle at time ``t`` (s), m (see the class)."""
        if self.obstacle is None:
            return float("inf")
        plant = loop.plant
        st = plant.model.state
        L = plant.needle.length_m
        if st.inserted_length_m <= 0.0:
            return float("inf")
        s = np.append(np.arange(st.free_length_m, L, CLEARANCE_STEP_M), L)
        centre = plant.displace(self.obstacle[0], t)
        d = np.linalg.norm(plant.model.points(s) - centre, axis=1)
        return float(d.min() - self.obstacle[1] - 0.5 * plant.true_needle.outer_diameter_m)

    def record_stop(self, loop: ClosedLoop) -> None:
        rec = self.series
        rec.append("command", np.zeros(6))
        rec.append("controller_ms", 0.0)
        rec.append("qp_iterations", 0)
        rec.append("qp_solve_ms", 0.0)
        rec.append("stretch_lookahead_m", rec.last("model_stretch_m"))
        rec.append("stretch_limited", False)
        rec.append("stretch_bound_active", False)
        self.statuses.append("stopped")

    def record_control(self, loop: ClosedLoop, control: ControlStep) -> None:
        rec, step, safe = self.series, control.record, control.limit
        rec.append("controller_ms", control.controller_ms)
        rec.append("command", control.command)
        rec.append("qp_iterations", step.iterations)
        rec.append("qp_solve_ms", step.solve_ms)
        rec.append("stretch_lookahead_m", safe.predicted_m)
        rec.append("stretch_limited", safe.limited)
        rec.append("stretch_bound_active", control.bound_active)
        self.statuses.append(step.status if not safe.reason else f"{step.status}; stretch guard {safe.reason}")

    def arrays(self) -> dict[str, np.ndarray]:
        """The series as arrays, one row per control period."""
        return self.series.arrays()
