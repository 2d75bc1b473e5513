"""Closed-loop targeting on the simulated phantom (paper Section III-C, and our predictive controller).

Loop, every control period (default 30 Hz):

1. the robot runs its servo loop (ruckig, 1 kHz) on the last command and
   reports its pose (odometry);
2. the phantom (plant) moves with its motion profile and takes the base pose;
   the cameras film it;
3. the estimator's model takes the odometry pose (and, with the UKF, the
   motion model's prediction of the tissue translation); on image frames
   (every frame at 30 Hz, one in 30 at 1 Hz) the UKF updates it;
4. the controller (reactive or predictive) computes the next base screw;
5. the tissue-safety monitor (:class:`~mpc_needle.tissue_stretch.StretchGuard`)
   limits it so that the model's lateral stretch stays within
   ``max_stretch_m`` over the next period, whatever the controller.

The run ends (``end_reason``) when the model tip reaches the target depth, at
the time limit, or, once the stretch bound has held the controller back for
``unreachable_after_s`` while the predicted miss stayed above the 1 mm reach
tolerance, as "target unreachable within the tissue-stretch bound (…)"; the
robot then stops, decelerating within its limits.  The targeting error is the
transversal distance between the *true* tip and the target, in the plane
perpendicular to the surface normal.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .cameras import StereoTracker
from .codegen import ModelFunctions
from .errors import ParameterError, check_seed
from .estimator_settings import MOTION_MODELS
from .motion_profiles import PROFILES
from .params import Discretisation, load_needle
from .phantom import Phantom, PhantomDraw, PhantomSettings
from .predictive_control import PredictiveController, PredictiveSettings
from .reactive_control import ReactiveController, ReactiveSettings
from .robot import Robot, load_robot
from .tissue_stretch import StretchGuard, lateral_basis, max_lateral_stretch
from .tracking import TrackingSettings, estimator_model, experiment_estimator, load_experiment_functions, \
    process_variance_for

CONTROLLERS = ("reactive", "predictive")
#: The phantom's cut path is saved every this many control periods (for animations).
CUT_PATH_EVERY = 10
#: Longest safety stop recorded after an unreachable end, s (the robot stops in ~0.2 s at its limits).
STOP_TIMEOUT_S = 5.0
#: A run reaches the target when its transversal error at the target depth is below this, m.
REACH_TOLERANCE_M = 1e-3


def unreachable_reason(bound_m: float) -> str:
    """The ``end_reason`` of a run stopped by the tissue-stretch bound ``bound_m`` (m)."""
    return f"target unreachable within the tissue-stretch bound ({bound_m * 1e3:.1f} mm)"


@dataclass(frozen=True)
class TargetingSettings:
    """Settings of one targeting run (SI units).

    Attributes
    ----------
    controller : {"reactive", "predictive"}
    ukf : bool
        Update the model's tissue translation with the UKF (else the model is never updated).
    rate_hz : float
        Imaging rate, Hz; divides ``control_rate_hz``.
    motion : str
        Phantom motion profile; ``manual`` moves only during the first half of the insertion.
    seed : int
    control_rate_hz : float
        Controller and camera frame rate, Hz.
    target_depth_m, target_lateral_m : float
        Target depth below the surface and distance from the initial needle axis, m.
    target_azimuth_deg : float
        Direction of the target from the axis, degrees from world +x (the bevel starts toward +y).
    robot : str
        Robot parameter file.
    reactive : ReactiveSettings
    predictive : PredictiveSettings
    motion_model : str
        UKF process model.
    model_stiffness_n_per_m2 : float
        K_T of the estimator's model, N/m² (paper: 3202).
    tip_bias_time_s : float
        With the UKF: time constant (s) of the low-pass estimate of the
        measured-minus-model tip offset, which the controllers remove from the
        target (offset-free control); 0 disables it.
    time_limit_factor : float
        The run stops after this many times the nominal insertion time.
    max_stretch_m : float
        Tissue-safety bound on the lateral stretch of the estimator's model, m
        (default 6 mm: a hard limit at twice the predictive controller's 3 mm
        planning bound, since the model's stretch also moves with the UKF's
        estimate -- it peaks at 4.8-4.9 mm in the paper's still and manual
        scenarios under predictive control).  The stretch guard limits every
        command of either controller to it, one control period ahead; the
        predictive controller plans within the smaller of this and its own
        ``stretch_bound_m``.
    unreachable_after_s : float
        The run ends as "target unreachable within the tissue-stretch bound"
        once, for this long without a break, the bound held the controller
        back (the guard changed the command, or the predictive controller's
        stretch constraints were active in its plan while planning at the
        safety bound itself, not below it) while the predicted miss
        (the MPC's predicted error at the target depth; for the reactive law
        the distance from the target to the model tip's axis) stayed above
        ``REACH_TOLERANCE_M`` or the guard had to stop the robot, s.
    discretisation : Discretisation
        Estimator model resolution.
    phantom : PhantomSettings
        The plant (motion is taken from ``motion``).
    tracker : StereoTracker
    """

    controller: str = "predictive"
    ukf: bool = True
    rate_hz: float = 30.0
    motion: str = "manual"
    seed: int = 0
    control_rate_hz: float = 30.0
    target_depth_m: float = 0.08
    target_lateral_m: float = 0.004
    target_azimuth_deg: float = 0.0
    robot: str = "needle-holder-6dof"
    reactive: ReactiveSettings = field(default_factory=ReactiveSettings)
    predictive: PredictiveSettings = field(default_factory=PredictiveSettings)
    motion_model: str = "random-walk"
    model_stiffness_n_per_m2: float = 3202.0
    tip_bias_time_s: float = 1.0
    time_limit_factor: float = 2.0
    max_stretch_m: float = 6e-3
    unreachable_after_s: float = 1.0
    discretisation: Discretisation = field(default_factory=Discretisation)
    phantom: PhantomSettings = field(default_factory=PhantomSettings)
    tracker: StereoTracker = field(default_factory=StereoTracker)

    def __post_init__(self) -> None:
        src = "target"
        if self.controller not in CONTROLLERS:
            raise ParameterError("controller", self.controller, " | ".join(CONTROLLERS), src)
        if self.motion not in PROFILES:
            raise ParameterError("motion", self.motion, " | ".join(PROFILES), src)
        if self.motion_model not in MOTION_MODELS:
            raise ParameterError("motion_model", self.motion_model, " | ".join(MOTION_MODELS), src)
        if not isinstance(self.ukf, bool):
            raise ParameterError("ukf", self.ukf, "true | false", src)
        check_seed(self.seed, src)
        if not (math.isfinite(self.control_rate_hz) and 1.0 <= self.control_rate_hz <= 1000.0):
            raise ParameterError("control_rate_hz", self.control_rate_hz, "1 <= rate <= 1000 Hz", src)
        ratio = self.control_rate_hz / self.rate_hz if self.rate_hz > 0 else math.inf
        if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ParameterError("rate", self.rate_hz, f"an imaging rate dividing {self.control_rate_hz:g} Hz", src)
        length = load_needle(self.phantom.needle).length_m
        if not (math.isfinite(self.target_depth_m) and 0.01 <= self.target_depth_m <= 0.9 * length):
            raise ParameterError("target_depth_m", self.target_depth_m, f"0.01 <= depth <= {0.9 * length:.3g} m", src)
        if not (math.isfinite(self.target_lateral_m) and 0 <= self.target_lateral_m <= 0.03):
            raise ParameterError("target_lateral_m", self.target_lateral_m, "0 <= offset <= 0.03 m", src)
        if not (math.isfinite(self.tip_bias_time_s) and 0.0 <= self.tip_bias_time_s <= 100.0):
            raise ParameterError("tip_bias_time_s", self.tip_bias_time_s, "0 <= time constant <= 100 s", src)
        if not (math.isfinite(self.time_limit_factor) and 1.0 <= self.time_limit_factor <= 10.0):
            raise ParameterError("time_limit_factor", self.time_limit_factor, "1 <= factor <= 10", src)
        if not (math.isfinite(self.max_stretch_m) and 1e-4 <= self.max_stretch_m <= 0.1):
            raise ParameterError("max_stretch_m", self.max_stretch_m, "1e-4 <= bound <= 0.1 m", src)
        if not (math.isfinite(self.unreachable_after_s) and 0.1 <= self.unreachable_after_s <= 1000.0):
            raise ParameterError("unreachable_after_s", self.unreachable_after_s, "0.1 <= time <= 1000 s", src)

    @property
    def nominal_duration_s(self) -> float:
        """Insertion time to the target depth at the nominal speed, s."""
        return self.target_depth_m / self.reactive.tip_speed_m_s

    def target_position(self, surface_point: np.ndarray, surface_normal: np.ndarray) -> np.ndarray:
        """Target position (m, world): ``target_depth_m`` along the normal below the surface point and
        ``target_lateral_m`` toward ``target_azimuth_deg`` in the surface plane (0° = world +x for a
        z-normal surface)."""
        a = math.radians(self.target_azimuth_deg)
        n = np.asarray(surface_normal, float) / np.linalg.norm(surface_normal)
        e1, e2 = lateral_basis(n)
        return (np.asarray(surface_point, float) + self.target_depth_m * n
                + self.target_lateral_m * (math.cos(a) * e1 + math.sin(a) * e2))

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return asdict(self)


@dataclass(frozen=True)
class TargetingResult:
    """One targeting run: summary figures and time series (SI units).

    Attributes
    ----------
    settings : TargetingSettings
    phantom : PhantomDraw
    targeting_error_m : float
        Transversal distance true tip – target when the run ended, m.
    final_depth_error_m : float
        True tip depth minus target depth when the run ended, m (the run
        stops on the model tip's depth).
    reached : bool
        The target depth was reached with an error below ``REACH_TOLERANCE_M`` (1 mm).
    end_reason : str
        "target depth reached" (the model tip reached the target depth),
        "time limit" (``time_limit_factor`` times the nominal insertion time),
        or "target unreachable within the tissue-stretch bound (6.0 mm)" (the bound in mm; see
        ``TargetingSettings.unreachable_after_s``; the robot then decelerates
        to rest within its limits, the stop recorded as "stopped" steps).
    series : dict of ndarray
        Per control period: ``times_s``, ``base_positions_m``, ``base_velocity``
        (6), ``command`` (6), ``true_tips_m``, ``model_tips_m``,
        ``measured_tips_m``, ``true_offsets_m``, ``estimated_offsets_m``,
        ``axis_distance_measured_m`` and ``axis_distance_model_m`` (the paper's
        Fig. 5 quantity), ``depth_m``, ``stretch_m`` (the phantom's, true,
        lateral stretch), ``model_stretch_m`` (the model's, which the guard
        bounds), ``model_stretch_moved_m`` (the model's after the robot's
        motion, before the estimator's update: what the commands did),
        ``stretch_lookahead_m`` (the model's after one period of the
        sent command), ``stretch_limited`` (the guard scaled the command),
        ``stretch_bound_active`` (the guard or the MPC's stretch constraints
        held the controller back), ``controller_ms`` (whole step),
        ``qp_iterations`` and ``qp_solve_ms`` (OSQP), and ``needle_points_m``
        (the phantom's needle at 40 arc lengths, (K, 40, 3)).
    qp_status : tuple of str
        Controller status per step ("solved", "fallback: …", "reactive",
        "reactive failed: stop", "stopped"; see
        :class:`~mpc_needle.reactive_control.StepRecord`).
    motion : dict
        Robot motion statistics (peaks, path, limits respected).
    target_m : ndarray
    cut_paths : tuple of (float, ndarray)
        The phantom's rest cut path (world, m) every ``CUT_PATH_EVERY`` control periods, with its time (s).
    seconds : float
        Wall time, s.
    """

    settings: TargetingSettings
    phantom: PhantomDraw
    targeting_error_m: float
    final_depth_error_m: float
    reached: bool
    end_reason: str
    series: dict
    qp_status: tuple
    motion: dict
    target_m: np.ndarray
    cut_paths: tuple
    seconds: float

    def summary(self) -> dict:
        """The ``--json`` object of ``mpc-needle target``."""
        s = self.series
        ms = s["controller_ms"]
        counts: dict = {}
        for st in self.qp_status:
            counts[st] = counts.get(st, 0) + 1
        err_model = np.linalg.norm(s["model_tips_m"] - s["measured_tips_m"], axis=1)
        return {
            "targeting_error_mm": round(self.targeting_error_m * 1e3, 4),
            "reached": bool(self.reached),
            "end_reason": self.end_reason,
            "max_tissue_stretch_mm": round(float(np.max(s["stretch_m"])) * 1e3, 4),
            "max_model_stretch_mm": round(float(np.max(s["model_stretch_m"])) * 1e3, 4),
            "stretch_bound_mm": round(self.settings.max_stretch_m * 1e3, 4),
            "stretch_limited_steps": int(np.sum(s["stretch_limited"])),
            "stretch_bound_active_steps": int(np.sum(s["stretch_bound_active"])),
            "controller_ms": {"median": round(float(np.median(ms)), 4), "p95": round(float(np.percentile(ms, 95)), 4)},
            "qp_status_counts": counts,
            "limits_respected": bool(self.motion["limits_respected"]),
            "clipped_commands": int(self.motion["clipped_commands"]),
            "nonfinite_commands": int(self.motion["nonfinite_commands"]),
            "ruckig_errors": int(self.motion["ruckig_errors"]),
            "braked_ticks": int(self.motion.get("braked_ticks", 0)),
            "final_depth_error_mm": round(self.final_depth_error_m * 1e3, 4),
            "base_path_length_mm": round(self.motion["path_length_m"] * 1e3, 3),
            "peak_velocity": [round(x, 6) for x in self.motion["peak_velocity"]],
            "peak_acceleration": [round(x, 6) for x in self.motion["peak_acceleration"]],
            "peak_jerk": [round(x, 5) for x in self.motion["peak_jerk"]],
            "model_tip_error_mm": [round(float(np.mean(err_model)) * 1e3, 4), round(float(np.std(err_model)) * 1e3, 4)],
            "duration_s": round(float(s["times_s"][-1]), 3),
            "controller": self.settings.controller, "ukf": self.settings.ukf, "rate_hz": self.settings.rate_hz,
            "motion": self.settings.motion, "seed": self.settings.seed, "phantom": self.phantom.to_dict(),
            "seconds": round(self.seconds, 3),
        }


def axis_distance(tip: np.ndarray, direction: np.ndarray, target: np.ndarray) -> float:
    """Distance (m) from ``target`` to the line through ``tip`` along ``direction`` (paper Fig. 5)."""
    d = direction / np.linalg.norm(direction)
    r = target - tip
    return float(np.linalg.norm(r - (r @ d) * d))


def _measured_direction(points: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Tip direction from the tracked points within 1 cm of the tip (least-squares line), as a tracker would."""
    near = points[:3]
    if len(near) < 2:
        return fallback
    c = near.mean(axis=0)
    _, _, vt = np.linalg.svd(near - c)
    d = vt[0]
    return d if d @ (near[0] - near[-1]) > 0 else -d


def run_targeting(settings: TargetingSettings | None = None,
                  functions: tuple[ModelFunctions, ModelFunctions] | None = None) -> TargetingResult:
    """One seeded closed-loop targeting run.

    Parameters
    ----------
    settings : TargetingSettings, optional
    functions : (ModelFunctions, ModelFunctions), optional
        Estimator and plant functions (see :func:`mpc_needle.tracking.load_experiment_functions`).

    Returns
    -------
    TargetingResult
    """
    s = settings or TargetingSettings()
    t_wall = time.perf_counter()
    if functions is None:
        functions = load_experiment_functions(TrackingSettings(discretisation=s.discretisation, phantom=s.phantom))
    est_funs, plant_funs = functions
    T_nom = s.nominal_duration_s
    t_end = s.time_limit_factor * T_nom
    until = 0.5 * T_nom if s.motion == "manual" else None
    plant = Phantom(replace(s.phantom, motion=s.motion, duration_s=t_end + 1.0, motion_until_s=until), seed=s.seed,
                    functions=plant_funs)
    needle = plant.needle
    model = estimator_model(needle, s.phantom, s.model_stiffness_n_per_m2, s.discretisation, est_funs)
    robot_params = load_robot(s.robot)
    p0, R0 = plant.initial_pose()
    robot = Robot(robot_params, p0, R0)
    target = s.target_position(plant.model.surface_point, plant.model.surface_normal)
    normal = plant.model.surface_normal
    est = None
    if s.ukf:
        est = experiment_estimator(model, s.motion_model, process_variance_for(s.rate_hz), s.tracker, s.rate_hz)
    dynamic = est is not None and est.settings.predicts_motion
    reactive = ReactiveController(s.reactive)
    predictive = s.predictive
    if predictive.stretch_bound_m > s.max_stretch_m:  # the MPC plans within the run's safety bound
        predictive = replace(predictive, stretch_bound_m=s.max_stretch_m)
    controller = PredictiveController(robot_params, predictive, fallback=reactive) \
        if s.controller == "predictive" else reactive
    rng = np.random.default_rng([int(s.seed), 0x7A5])
    dt = 1.0 / s.control_rate_hz
    guard = StretchGuard(s.max_stretch_m, dt)
    plans_at_bound = s.controller == "predictive" and predictive.stretch_bound_m >= s.max_stretch_m
    held_needed = int(math.ceil(s.unreachable_after_s / dt - 1e-9))  # control steps held back, in a row
    held = 0
    stopping, t_stop = False, math.inf
    every = int(round(s.control_rate_hz / s.rate_hz))
    L = needle.length_m
    keys = ("times_s", "base_positions_m", "base_velocity", "command", "true_tips_m", "model_tips_m",
            "measured_tips_m", "true_offsets_m", "estimated_offsets_m", "axis_distance_measured_m",
            "axis_distance_model_m", "depth_m", "stretch_m", "model_stretch_m", "model_stretch_moved_m",
            "stretch_lookahead_m",
            "stretch_limited", "stretch_bound_active", "controller_ms", "qp_iterations", "qp_solve_ms",
            "needle_points_m")
    rec: dict = {k: [] for k in keys}
    statuses = []
    t_img = None
    bias = np.zeros(3)  # low-pass of measured minus model tip (offset-free control)
    shape_s = np.linspace(0.0, L, 40)
    cut_paths: list = []
    k = 0
    end_reason = "time limit"
    while True:
        t = k * dt
        if k:
            robot.advance(dt)
        p, R = robot.position, robot.rotation
        plant.move(t, p, R)
        pst = plant.model.state
        arcs = s.tracker.arc_lengths(L, pst.free_length_m)
        pts = s.tracker.observe(plant.model.points(arcs), rng)
        if dynamic and t_img is not None:
            model.tissue_offset = est.offset_after(t - t_img)
        model.update(p, R)
        moved_stretch = None  # the model's stretch after the motion, before the estimator moves its tissue
        if est is not None and k % every == 0:
            moved_stretch = guard.stretch(model)
            est.step(pts, arcs, dt=1.0 / s.rate_hz if t_img is None else t - t_img)
            t_img = t
            model.refresh()
            if s.tip_bias_time_s > 0 and model.state.inserted_length_m > 0.01:
                a = 1.0 - math.exp(-(1.0 / s.rate_hz) / s.tip_bias_time_s)
                bias += a * (pts[0] - model.state.tip - bias)
        mst = model.state
        depth = float(normal @ (mst.tip - plant.model.surface_point))
        meas_dir = _measured_direction(pts, R[:, 2])
        rec["times_s"].append(t)
        rec["base_positions_m"].append(p.copy())
        rec["base_velocity"].append(robot.velocity)
        rec["true_tips_m"].append(pst.tip.copy())
        rec["model_tips_m"].append(mst.tip.copy())
        rec["measured_tips_m"].append(pts[0].copy())
        rec["true_offsets_m"].append(plant.offset)
        rec["estimated_offsets_m"].append(model.tissue_offset)
        rec["axis_distance_measured_m"].append(axis_distance(pts[0], meas_dir, target))
        rec["axis_distance_model_m"].append(axis_distance(mst.tip, mst.tip_direction, target))
        rec["depth_m"].append(depth)
        rec["stretch_m"].append(max_lateral_stretch(plant.model))
        rec["needle_points_m"].append(plant.model.points(shape_s))
        if k % CUT_PATH_EVERY == 0:
            cut_paths.append((t, plant.model.cut_path_points()[1]))
        model_stretch = guard.stretch(model)
        rec["model_stretch_m"].append(model_stretch)
        rec["model_stretch_moved_m"].append(model_stretch if moved_stretch is None else moved_stretch)
        if not stopping and held >= held_needed:  # the bound has held the controller back for too long: stop
            stopping, end_reason, t_stop = True, unreachable_reason(s.max_stretch_m), t
        if stopping or depth >= s.target_depth_m or t >= t_end:
            if not stopping and depth >= s.target_depth_m:
                end_reason = "target depth reached"
            rec["command"].append(np.zeros(6))
            rec["controller_ms"].append(0.0)
            rec["qp_iterations"].append(0)
            rec["qp_solve_ms"].append(0.0)
            rec["stretch_lookahead_m"].append(model_stretch)
            rec["stretch_limited"].append(False)
            rec["stretch_bound_active"].append(False)
            statuses.append("stopped")
            # a safety stop: the robot decelerates to rest within its limits, and the motion is recorded
            # (the other ends leave the needle where it is)
            if not stopping or robot.at_rest:
                break
            if t - t_stop > STOP_TIMEOUT_S:  # never expected: a stop takes ~0.2 s at these limits
                end_reason += f"; the robot was not at rest {STOP_TIMEOUT_S:g} s after the stop"
                break
            robot.set_command(np.zeros(6))
            k += 1
            continue
        t0 = time.perf_counter()
        aim = target - bias  # the model tip aims here so that the measured tip reaches the target
        offset_at = (lambda tau, t=t: est.offset_after(t + tau - t_img)) if dynamic else None
        step = controller.step(model, aim, robot.velocity, offset_at)
        rec["controller_ms"].append(1e3 * (time.perf_counter() - t0))
        safe = guard.limit(model, step.command, robot)
        rec["command"].append(safe.command)
        rec["qp_iterations"].append(step.iterations)
        rec["qp_solve_ms"].append(step.solve_ms)
        rec["stretch_lookahead_m"].append(safe.predicted_m)
        rec["stretch_limited"].append(safe.limited)
        # the MPC's own stretch rows count only where they are the safety bound: below it they are
        # its planning choice, and it may then plan to the target depth and miss
        bound_active = safe.limited or (step.stretch_limited and plans_at_bound)
        rec["stretch_bound_active"].append(bound_active)
        statuses.append(step.status if not safe.reason else f"{step.status}; stretch guard {safe.reason}")
        miss = step.predicted_axis_error_m
        if not math.isfinite(miss):
            miss = axis_distance(mst.tip, mst.tip_direction, aim)
        # held back: the bound keeps the controller from its command while the target is not being
        # reached, or the guard has to stop the robot (no way on within the bound)
        stopped_by_guard = safe.limited and not safe.command.any()
        held = held + 1 if bound_active and (miss > REACH_TOLERANCE_M or stopped_by_guard) else 0
        robot.set_command(safe.command)
        k += 1
    series = {key: np.array(v) for key, v in rec.items()}
    true_tip = series["true_tips_m"][-1]
    r = true_tip - target
    err = float(np.linalg.norm(r - (r @ normal) * normal))
    ms = robot.stats()
    motion = {"peak_velocity": ms.peak_velocity.tolist(), "peak_acceleration": ms.peak_acceleration.tolist(),
              "peak_jerk": ms.peak_jerk.tolist(), "path_length_m": ms.path_length_m,
              "rotation_rad": ms.rotation_rad, "limits_respected": ms.limits_respected,
              "clipped_commands": ms.clipped_commands, "nonfinite_commands": ms.nonfinite_commands,
              "ruckig_errors": ms.ruckig_errors, "braked_ticks": ms.braked_ticks,
              "max_velocity": list(robot_params.max_velocity), "max_acceleration": list(robot_params.max_acceleration),
              "max_jerk": list(robot_params.max_jerk)}
    depth_err = float(normal @ (true_tip - target))
    reached = end_reason == "target depth reached" and err < REACH_TOLERANCE_M
    return TargetingResult(s, plant.draw, err, depth_err, reached, end_reason, series, tuple(statuses), motion, target,
                           tuple(cut_paths), time.perf_counter() - t_wall)
