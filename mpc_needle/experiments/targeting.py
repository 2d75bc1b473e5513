"""Closed-loop targeting on the simulated phantom (paper Section III-C, and our predictive controller).

:func:`run_targeting` builds a :class:`~mpc_needle.experiments.closed_loop.ClosedLoop`
from :class:`~mpc_needle.experiments.targeting_settings.TargetingSettings`:
a ruckig robot holding the needle, the phantom, the two cameras (with any
injected faults and latency), the estimator's model with its UKF, the
reactive or predictive controller behind the tissue-stretch guard, and
steps it once per control period until :class:`TargetingSupervisor` ends the run.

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
from dataclasses import replace

import numpy as np

from ..control.obstacle import Obstacle
from ..control.predictive import PredictiveController
from ..control.reactive import ReactiveController
from ..control.safety_guard import StretchGuard
from ..control.tip_bias import TipBias
from ..errors import check_range
from ..estimation.factory import estimator_model, make_updater
from ..model.codegen.build import ModelFunctions
from ..model.robot_params import load_robot
from ..model.tissue_stretch import lateral_basis
from ..sim.camera_feed import CameraFeed
from ..sim.image_pipeline import ImagePipeline
from ..sim.phantom import Phantom
from ..sim.random_streams import stream
from ..sim.robot import Robot
from ..sim.ultrasound_feed import UltrasoundFeed
from .blas import one_blas_thread
from .closed_loop import ClosedLoop, ControlStep, Supervisor
from .functions import load_experiment_functions
from .image_guidance import predicted_needle
from .targeting_recorder import TargetingRecorder, axis_distance
from .targeting_result import REACH_TOLERANCE_M, TargetingResult
from .targeting_settings import TargetingSettings

__all__ = ["run_targeting", "build_targeting_loop", "TargetingSupervisor", "unreachable_reason", "STOP_TIMEOUT_S"]

#: Longest safety stop recorded after an unreachable end, s (the robot stops in ~0.2 s at its limits).
STOP_TIMEOUT_S = 5.0


def unreachable_reason(bound_m: float) -> str:
    """The ``end_reason`` of a run stopped by the tissue-stretch bound ``bound_m`` (m)."""
    return f"target unreachable within the tissue-stretch bound ({bound_m * 1e3:.1f} mm)"


class TargetingSupervisor(Supervisor):
    """End conditions of a targeting run.

    The run ends when the model tip reaches the target depth or at the time
    limit (the needle is left where it is), or, once the stretch bound has held
    the controller back for ``unreachable_after_s`` in a row while the target
    was not being reached, as unreachable: the robot then stops within its limits
    (at most :data:`STOP_TIMEOUT_S`) and the stop is recorded.

    Parameters
    ----------
    settings : TargetingSettings
    recorder : TargetingRecorder
        Gives the model tip's depth.
    """

    def __init__(self, settings: TargetingSettings, recorder: TargetingRecorder) -> None:
        self.settings = settings
        self.recorder = recorder
        dt = 1.0 / settings.control_rate_hz
        self.t_end = settings.time_limit_factor * settings.nominal_duration_s
        self.held_needed = int(math.ceil(settings.unreachable_after_s / dt - 1e-9))  # periods held back, in a row
        self.held = 0
        self.stopping = False
        self.t_stop = math.inf
        self.end_reason = "time limit"

    def stops(self, loop: ClosedLoop) -> bool:
        s, t = self.settings, loop.time_s
        depth = self.recorder.depth(loop.model)
        # a target in the tissue is reached at its measured depth; one fixed in space at the set depth
        goal = self.recorder.depth_of(loop.target_m) if loop.target_truth is not None else s.target_depth_m
        if not self.stopping and self.held >= self.held_needed:  # held back for too long: stop
            self.stopping, self.end_reason, self.t_stop = True, unreachable_reason(s.max_stretch_m), t
        if self.stopping or depth >= goal or t >= self.t_end:
            if not self.stopping and depth >= goal:
                self.end_reason = "target depth reached"
            return True
        return False

    def finished(self, loop: ClosedLoop) -> bool:
        # a safety stop: the robot decelerates to rest within its limits and the motion is recorded
        # (the other ends leave the needle where it is)
        if not self.stopping or loop.base.at_rest:
            return True
        if loop.time_s - self.t_stop > STOP_TIMEOUT_S:  # never expected: a stop takes ~0.2 s at these limits
            self.end_reason += f"; the robot was not at rest {STOP_TIMEOUT_S:g} s after the stop"
            return True
        return False

    def note(self, loop: ClosedLoop, control: ControlStep) -> None:
        # held back: the bound keeps the controller from its command while the target is not being
        # reached, or the guard has to stop the robot (no way on within the bound)
        miss = control.record.predicted_axis_error_m
        if not math.isfinite(miss):
            mst = loop.model.state
            miss = axis_distance(mst.tip, mst.tip_direction, control.aim_m)
        stopped_by_guard = control.limit.limited and not control.limit.command.any()
        held_back = control.bound_active and (miss > REACH_TOLERANCE_M or stopped_by_guard)
        self.held = self.held + 1 if held_back else 0


def build_targeting_loop(settings: TargetingSettings,
                         functions: tuple[ModelFunctions, ModelFunctions] | None = None
                         ) -> tuple[ClosedLoop, TargetingSupervisor, TargetingRecorder]:
    """The closed loop of one targeting run, ready to step (see :func:`run_targeting`)."""
    s = settings
    est_funs, plant_funs = functions or load_experiment_functions(s)
    t_end = s.time_limit_factor * s.nominal_duration_s
    until = 0.5 * s.nominal_duration_s if s.motion == "manual" else None
    plant = Phantom(replace(s.phantom, motion=s.motion, duration_s=t_end + 1.0, motion_until_s=until), seed=s.seed,
                    functions=plant_funs)
    model = estimator_model(plant.needle, s.phantom.tissue, s.phantom.bevel_direction, s.model_stiffness_n_per_m2,
                            s.discretisation, est_funs)
    updater = make_updater(model, ukf=s.ukf and not s.oracle, motion_model=s.motion_model, rate_hz=s.rate_hz,
                           measurement_std_m=s.tracker.noise_std_m, max_delay_s=s.max_delay_s)
    robot_params = load_robot(s.robot)
    robot = Robot(robot_params, *plant.initial_pose())
    surface_point, normal = plant.surface_point, plant.surface_normal  # where the model puts the surface
    target = s.target_position(surface_point, normal)
    pipeline = None
    if s.tracker_kind == "images":  # the renderer draws the plant's own needle and surface
        pipeline = ImagePipeline(s.imaging, s.seed, needle_length_m=plant.needle.length_m,
                                 needle_diameter_m=plant.true_needle.outer_diameter_m,
                                 surface_point_m=plant.model.surface_point, surface_normal=normal)
    if s.tracker_kind == "ultrasound":  # the probe images the plant's own needle and tissue, at the imaging rate
        scanner = replace(s.ultrasound.scanner, probe=replace(s.ultrasound.scanner.probe, volume_rate_hz=s.rate_hz))
        pipeline = feed = UltrasoundFeed(replace(s.ultrasound, scanner=scanner, full_volume_every=0), s.seed,
                                         period_s=1.0 / s.control_rate_hz, needle_length_m=plant.needle.length_m,
                                         needle_diameter_m=plant.true_needle.outer_diameter_m,
                                         insertion_axis=plant.initial_pose()[1][:, 2],
                                         surface_point_m=plant.model.surface_point, surface_normal=normal)
    else:
        feed = CameraFeed(pipeline or s.tracker, "targeting-camera", s.seed, s.faults,
                          needle_length_m=plant.needle.length_m, surface_point_m=surface_point, surface_normal=normal,
                          processing_s=(1.0 / s.control_rate_hz if pipeline is not None else 0.0) + s.image_latency_s)
    reactive = ReactiveController(s.reactive)
    predictive = s.predictive
    if s.controller == "predictive":  # the MPC plans within it, less its stretch margin
        check_range("max_stretch_m", s.max_stretch_m, predictive.stretch_margin_m, None,
                    "targeting (above the predictive controller's stretch_margin_m)", unit="m", low_open=True)
    if predictive.stretch_bound_m > s.max_stretch_m:  # the MPC plans within the run's safety bound
        predictive = replace(predictive, stretch_bound_m=s.max_stretch_m)
    if predictive.obstacle_stretch_bound_m is not None and predictive.obstacle_stretch_bound_m > s.max_stretch_m:
        predictive = replace(predictive, obstacle_stretch_bound_m=s.max_stretch_m)
    centre = s.obstacle_centre(surface_point, normal)  # known in the model's frame, like the target
    obstacle = Obstacle(tuple(centre), s.obstacle_radius_m, s.obstacle_clearance_m) if centre is not None else None
    controller = PredictiveController(robot_params, predictive, fallback=reactive, obstacle=obstacle,
                                      target_moves=s.target_moves) if s.controller == "predictive" else reactive
    guard = StretchGuard(s.max_stretch_m, 1.0 / s.control_rate_hz)
    recorder = TargetingRecorder(guard, target, surface_point, normal,
                                 (centre, s.obstacle_radius_m) if centre is not None else None)
    supervisor = TargetingSupervisor(s, recorder)
    tip_bias = TipBias(s.tip_bias_time_s, 1.0 / s.rate_hz)  # visual feedback, with or without the UKF
    loop = ClosedLoop(robot, plant, feed, updater, period_s=1.0 / s.control_rate_hz, image_every=s.image_every,
                      controller=controller, guard=guard, target_m=target, tip_bias=tip_bias, recorder=recorder,
                      supervisor=supervisor,
                      plans_at_bound=s.controller == "predictive" and controller.planning_bound_m >= s.max_stretch_m,
                      prediction=(lambda t: predicted_needle(updater, t, prior=s.tracker_kind == "ultrasound"))
                      if pipeline is not None else None,
                      target_truth=(lambda t: plant.displace(target, t)) if s.target_moves else None,
                      target_rng=stream("target-camera", s.seed) if s.target_moves else None,
                      target_noise_m=s.tracker.noise_std_m,
                      obstacle_truth=(lambda t: plant.displace(centre, t)) if centre is not None else None,
                      obstacle_rng=stream("obstacle-camera", s.seed) if centre is not None else None,
                      tissue_point_window_s=s.tissue_point_window_s, oracle=s.oracle)
    return loop, supervisor, recorder


@one_blas_thread
def run_targeting(settings: TargetingSettings | None = None,
                  functions: tuple[ModelFunctions, ModelFunctions] | None = None) -> TargetingResult:
    """One seeded closed-loop targeting run.

    Parameters
    ----------
    settings : TargetingSettings, optional
    functions : (ModelFunctions, ModelFunctions), optional
        Estimator and plant functions (see :func:`~mpc_needle.experiments.functions.load_experiment_functions`).

    Returns
    -------
    TargetingResult

    Examples
    --------
    A short trial: the reactive law with the UKF and 30 Hz images, still tissue, a target 2 cm deep and 1 mm off
    the axis (a few seconds):

    >>> import mpc_needle as mn
    >>> run = mn.run_targeting(mn.TargetingSettings(controller="reactive", motion="still", target_depth_m=0.02,
    ...                                             target_lateral_m=0.001, seed=0))
    >>> run.end_reason, run.reached                       # reached: the true tip within 1 mm of the target
    ('target depth reached', True)
    >>> bool(run.summary()["targeting_error_mm"] < 1.0)
    True
    """
    s = settings or TargetingSettings()
    t_wall = time.perf_counter()
    loop, supervisor, recorder = build_targeting_loop(s, functions)
    while not loop.done:
        loop.step()
    series = recorder.arrays()
    normal = loop.plant.surface_normal
    target = loop.true_target_m(float(series["times_s"][-1]))  # where the target is at the end
    true_tip = series["true_tips_m"][-1]
    r = true_tip - target
    err = float(np.linalg.norm(r - (r @ normal) * normal))
    robot = loop.base
    ms, p = robot.stats(), robot.params
    motion = {"peak_velocity": ms.peak_velocity.tolist(), "peak_acceleration": ms.peak_acceleration.tolist(),
              "peak_jerk": ms.peak_jerk.tolist(), "path_length_m": ms.path_length_m,
              "rotation_rad": ms.rotation_rad, "limits_respected": ms.limits_respected,
              "clipped_commands": ms.clipped_commands, "nonfinite_commands": ms.nonfinite_commands,
              "ruckig_errors": ms.ruckig_errors, "braked_ticks": ms.braked_ticks,
              "max_velocity": list(p.max_velocity), "max_acceleration": list(p.max_acceleration),
              "max_jerk": list(p.max_jerk)}
    depth_err = float(normal @ (true_tip - target))
    reached = supervisor.end_reason == "target depth reached" and err < REACH_TOLERANCE_M
    updater = loop.updater
    estimation = {"timeline": updater.timeline.stats().to_dict() if updater.timeline is not None else {},
                  "estimator_log": updater.estimator.log.counters() if updater.estimator is not None else {}}
    tracker = loop.feed.tracker.summary() if s.tracker_kind in ("images", "ultrasound") else {}
    return TargetingResult(s, loop.plant.draw, err, depth_err, reached, supervisor.end_reason, series,
                           tuple(recorder.statuses), motion, target, tuple(recorder.cut_paths),
                           time.perf_counter() - t_wall, estimation, tracker, perception_floor(loop, target))


def aim_decomposition(loop: ClosedLoop, target_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The end of a run across the surface normal, m (2-vectors): the error, true tip minus the true target
    ``target_m``; and what the controller left, its estimate of the tip (the model tip plus the tip correction)
    minus its aim (the target as last measured).  Their difference is the perception floor
    (:attr:`TargetingResult.perception_floor_m`)."""
    across = lateral_basis(loop.plant.surface_normal)
    error = across @ (loop.plant.model.state.tip - np.asarray(target_m, float))
    estimate = loop.model.state.tip + (loop.tip_bias.bias_m if loop.tip_bias is not None else 0.0)
    return error, across @ (estimate - loop.target_m)


def perception_floor(loop: ClosedLoop, target_m: np.ndarray) -> float:
    """The perception floor at the end of a run, m: the length of the error minus what the controller left
    (:func:`aim_decomposition`)."""
    error, control = aim_decomposition(loop, target_m)
    return float(np.linalg.norm(error - control))
