"""The closed loop of every simulated experiment: one :meth:`ClosedLoop.step` per control period.

One period, in order (the path of a camera frame through the loop):

1. **robot** -- the base follows the last command for one period
   (:meth:`Robot.step <mpc_needle.sim.robot.Robot.step>`: ruckig at the servo
   rate) and reports its pose (odometry);
2. **plant** -- the phantom moves with its motion profile and takes the base
   pose (:meth:`Phantom.step <mpc_needle.sim.phantom.Phantom.step>`);
3. **cameras** -- they film the phantom's needle; at image periods the
   frame, with any injected faults, is sent, and the frames whose latency has
   passed arrive (:meth:`CameraFeed.step <mpc_needle.sim.camera_feed.CameraFeed.step>`);
4. **timeline and estimator** -- the estimator's model takes the odometry
   pose and the arrived frames, each applied in capture order with the model
   of its capture time, and the UKF's estimate
   (:meth:`ModelUpdater.step <mpc_needle.estimation.model_updater.ModelUpdater.step>`);
   the visual tip correction takes the measured tips, with or without the UKF
   (:meth:`TipBias.step <mpc_needle.control.tip_bias.TipBias.step>`; paper
   eq. 14: the desired tip velocity comes from visual feedback, the UKF
   changes only the model);
5. **supervisor** -- the run's end conditions (target depth, time limit,
   unreachable within the stretch bound); a stopping run commands zero;
6. **controller** -- the next base screw
   (:meth:`Controller.step <mpc_needle.control.protocol.Controller.step>`);
7. **safety guard** -- the command is limited so that the model's tissue
   stretch stays within its bound
   (:meth:`StretchGuard.step <mpc_needle.control.safety_guard.StretchGuard.step>`)
   and sent to the robot.  A model that no filter updates is checked with its
   tissue placed where its tip meets the measured one
   (:attr:`ClosedLoop.stretch_offset_m`, :mod:`mpc_needle.estimation.tip_placement`); with a motion model that
   forecasts, where the forecast puts the tissue at the end of the period.

A recorder (see :class:`Recorder`) is shown each period's state and command
and owns the series.  A loop without a controller (the soak test) moves a
scripted base and stops after step 4.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..control.protocol import Controller, StepRecord
from ..control.safety_guard import StretchGuard, StretchLimit
from ..control.tip_bias import TipBias
from ..estimation.model_updater import TIP_GATE_M, ModelUpdate, ModelUpdater
from ..estimation.tip_placement import tissue_offset_for_tip
from ..estimation.tissue_point import TissuePointTrack
from ..model.needle_model import NeedleModel
from ..sim.camera_feed import CameraFeed, FeedStep
from ..sim.phantom import Phantom

__all__ = ["ClosedLoop", "ControlStep", "Recorder", "Supervisor"]


@dataclass(frozen=True)
class ControlStep:
    """The control part of one period.

    Attributes
    ----------
    record : StepRecord
        What the controller returned.
    limit : StretchLimit or None
        What the safety guard did to its command (None without a guard).
    command : ndarray, shape (6,)
        The screw sent to the robot, m/s and rad/s.
    controller_ms : float
        Wall time of the controller's step, ms.
    aim_m : ndarray, shape (3,)
        Where the model tip was aimed (the target minus the tip bias), m.
    bound_active : bool
        The tissue-stretch safety bound held the controller back: the guard changed its command, or
        the controller's own stretch constraints were active while it plans at the safety bound.
    """

    record: StepRecord
    limit: StretchLimit | None
    command: np.ndarray
    controller_ms: float
    aim_m: np.ndarray
    bound_active: bool = False


class Recorder:
    """Receives each period of a :class:`ClosedLoop`; the default records nothing (subclass it)."""

    def before_frames(self, model: NeedleModel) -> None:
        """The estimator's model after the odometry update, before this period's frames are applied."""

    def record_state(self, loop: ClosedLoop, feed: FeedStep, update: ModelUpdate) -> None:
        """This period's state, after sensing and estimation."""

    def record_stop(self, loop: ClosedLoop) -> None:
        """The supervisor stopped the run in this period (the command is zero)."""

    def record_control(self, loop: ClosedLoop, control: ControlStep) -> None:
        """This period's command."""


class Supervisor:
    """End conditions of a run; the default never ends it (subclass it)."""

    def stops(self, loop: ClosedLoop) -> bool:
        """True if the run stops (commands zero) in this period."""
        return False

    def finished(self, loop: ClosedLoop) -> bool:
        """After a stop: True if the loop is done (no more periods)."""
        return True

    def note(self, loop: ClosedLoop, control: ControlStep) -> None:
        """This period's command (e.g. to count how long a bound holds the controller back)."""


class ClosedLoop:
    """Robot → plant → cameras → timeline → estimator → controller → safety guard, once per period.

    Parameters
    ----------
    base : Robot or ScriptedInsertion
        What moves the needle base: ``step(duration_s)``, ``position``, ``rotation``, ``velocity``,
        and ``set_command(screw)`` if there is a controller.
    plant : Phantom
        The simulated tissue and needle (the truth).
    feed : CameraFeed
        The cameras and what they send.
    updater : ModelUpdater
        The estimator's model and its visual updates.
    period_s : float
        Control period, s.
    image_every : int
        Periods per image frame (the imaging rate is 1 / (``image_every`` × ``period_s``)).
    controller : Controller, optional
        None: no control (a scripted base).
    guard : StretchGuard, optional
        Safety filter on every command.
    target_m : ndarray, optional
        The target, m (world); required with a controller.
    tip_bias : TipBias, optional
        The visual tip correction of the aim (measured minus model tip, low-passed), with or without a UKF.
        Image frames are captured when the updater or it uses them.
    recorder : Recorder, optional
    supervisor : Supervisor, optional
    plans_at_bound : bool
        The controller plans within the guard's own bound, so that its active stretch constraints count
        as the bound holding it back (see :attr:`ControlStep.bound_active`).
    prediction : callable, optional
        ``t -> (points, covariances)`` of the predicted needle, or None: where an image tracker searches
        (:func:`~mpc_needle.experiments.image_guidance.predicted_needle`).
    target_truth : callable, optional
        ``t -> true target (m)`` of a target that moves with the tissue, or None for one fixed at ``target_m``.
        The controllers then aim at its measurement: at each arrived frame, the true target at the frame's
        capture plus ``target_rng``'s noise (``target_noise_m`` per coordinate), held until the next; or,
        with ``tissue_point_window_s`` and a UKF, the average of those detections in the estimated tissue frame
        (:class:`~mpc_needle.estimation.tissue_point.TissuePointTrack`), placed with the translation estimated
        each period.
    target_rng : numpy.random.Generator, optional
    target_noise_m : float
        Standard deviation of the target's (and the obstacle's) measurement per coordinate, m.
    obstacle_truth : callable, optional
        ``t -> true centre (m)`` of an obstacle in the tissue, or None.  It is measured like a moving target
        (``obstacle_rng``'s noise, and averaged like it), and the controller gets the result
        (:attr:`obstacle_m`).  The UKF's translation alone is no estimate of it: in a plant that is not the model
        the filter's translation also absorbs the model's error (2.3 mm in still tissue in the obstacle scenario,
        seed 0), which is why the average takes in only a window of frames.
    obstacle_rng : numpy.random.Generator, optional
    tissue_point_window_s : float, optional
        Average the target's and the obstacle's detections captured within this many seconds of the newest in the
        tissue frame of the UKF's estimate (:class:`~mpc_needle.estimation.tissue_point.TissuePointTrack`).  None,
        0, or a loop without a UKF: the newest detection, held.  Either way a detection that arrives after a
        later-captured one is not used.
    oracle : bool
        Give the controller and the guard the plant's truth instead of sensing (the oracle floor; see
        :attr:`~mpc_needle.experiments.targeting_settings.TargetingSettings.oracle`).  The updater must have no
        estimator; no frames are captured.
    """

    def __init__(self, base, plant: Phantom, feed: CameraFeed, updater: ModelUpdater, *, period_s: float,
                 image_every: int = 1, controller: Controller | None = None, guard: StretchGuard | None = None,
                 target_m: np.ndarray | None = None, tip_bias: TipBias | None = None,
                 recorder: Recorder | None = None, supervisor: Supervisor | None = None,
                 plans_at_bound: bool = False, prediction=None, target_truth=None, target_rng=None,
                 target_noise_m: float = 0.0, obstacle_truth=None, obstacle_rng=None,
                 tissue_point_window_s: float | None = None, oracle: bool = False) -> None:
        if controller is not None and target_m is None:
            raise ValueError("a controlled loop needs a target")
        if oracle and updater.estimator is not None:
            raise ValueError("an oracle loop gives the model the plant's truth: its updater has no estimator")
        self.oracle = bool(oracle)
        self.base, self.plant, self.feed, self.updater = base, plant, feed, updater
        self.period_s = float(period_s)
        self.image_every = int(image_every)
        self.controller, self.guard, self.tip_bias = controller, guard, tip_bias
        self.target_m = None if target_m is None else np.asarray(target_m, float)
        self.recorder = recorder or Recorder()
        self.supervisor = supervisor or Supervisor()
        self.plans_at_bound = bool(plans_at_bound)
        self.prediction = prediction
        self.target_truth, self.target_rng, self.target_noise_m = target_truth, target_rng, float(target_noise_m)
        self._target_capture_s = -np.inf
        if target_truth is not None and target_rng is None:
            raise ValueError("a moving target needs the generator of its measurement noise")
        if obstacle_truth is not None and obstacle_rng is None:
            raise ValueError("an obstacle needs the generator of its measurement noise")
        self.obstacle_truth, self.obstacle_rng = obstacle_truth, obstacle_rng
        averaged = bool(tissue_point_window_s) and updater.estimator is not None

        def track(truth) -> TissuePointTrack | None:
            return TissuePointTrack(tissue_point_window_s) if averaged and truth is not None else None

        self._target_track, self._obstacle_track = track(target_truth), track(obstacle_truth)
        #: The obstacle's centre as measured (the newest detection, or the track's estimate now), m (world; None
        #: before the first frame or without one).
        self.obstacle_m: np.ndarray | None = None
        self._obstacle_capture_s = -np.inf
        self.periods = 0
        self.done = False
        self.last_update: ModelUpdate | None = None
        self.last_feed: FeedStep | None = None
        self._stretch_offset: np.ndarray | None = None

    @property
    def model(self) -> NeedleModel:
        """The estimator's model."""
        return self.updater.model

    @property
    def stretch_offset_m(self) -> np.ndarray | None:
        """Where the stretch checks place the model's tissue, m (world), or None for the model's own.

        None when a UKF updates the model.  Without one, the translation that puts the model tip on the measured
        tip (the model tip plus the tip correction), set at each frame that moves the correction
        (:func:`~mpc_needle.estimation.tip_placement.tissue_offset_for_tip`); the model's own before the first.
        """
        if self.updater.estimator is not None or self.tip_bias is None:
            return None
        return self.model.tissue_offset if self._stretch_offset is None else self._stretch_offset

    def true_target_m(self, t_s: float | None = None) -> np.ndarray | None:
        """The true target at time ``t_s`` (default now), m (world): ``target_m`` if it is fixed in space."""
        if self.target_truth is None:
            return self.target_m
        return np.asarray(self.target_truth(self.time_s if t_s is None else t_s), float)

    def _measure(self, frames, since_s: float, truth, rng,
                 track: TissuePointTrack | None) -> tuple[float, np.ndarray | None]:
        """A point of the tissue measured in each arrived frame captured after ``since_s`` (s): ``truth`` at the
        frame's capture plus ``rng``'s noise (``target_noise_m`` per coordinate).  Returns the newest capture
        time and the point (m): the newest measurement, or with a ``track`` its estimate now from all it keeps
        (each measurement added with the UKF's translation at its capture); ``since_s`` and None if no frame is
        newer and there is no track with a measurement."""
        value = None
        for frame in frames:
            if frame.capture_s > since_s:
                since_s = frame.capture_s
                noise = rng.normal(0.0, self.target_noise_m, 3) if self.target_noise_m > 0 else 0.0
                value = np.asarray(truth(frame.capture_s), float) + noise
                if track is not None:
                    track.add(frame.capture_s, value, self.updater.offset_at(frame.capture_s))
        if track is not None and len(track):
            value = track.estimate(self.updater.offset_at(self.time_s))
        return since_s, value

    def _measure_target(self, frames) -> None:
        """A moving target's measurement from the arrived frames (see :meth:`_measure`)."""
        self._target_capture_s, value = self._measure(frames, self._target_capture_s, self.target_truth,
                                                      self.target_rng, self._target_track)
        if value is not None:
            self.target_m = value

    def _measure_obstacle(self, frames) -> None:
        """The obstacle's measurement from the arrived frames (see :meth:`_measure`)."""
        self._obstacle_capture_s, value = self._measure(frames, self._obstacle_capture_s, self.obstacle_truth,
                                                        self.obstacle_rng, self._obstacle_track)
        if value is not None:
            self.obstacle_m = value

    @property
    def time_s(self) -> float:
        """Time of the current (or next) period, s."""
        return self.periods * self.period_s

    def step(self) -> None:
        """Run one control period (see the module notes); sets :attr:`done` when the supervisor ends the run."""
        if self.done:
            raise RuntimeError("the loop has finished")
        t = self.time_s
        if self.periods:
            self.base.step(self.period_s)
        p, R = self.base.position, self.base.rotation
        self.plant.step(t, p, R)
        feed, update = self._truth(t, p, R) if self.oracle else self._sense(t, p, R)
        self.last_feed, self.last_update = feed, update
        self.recorder.record_state(self, feed, update)
        if self.controller is None:
            self.periods += 1
            return
        if self.supervisor.stops(self):
            self.recorder.record_stop(self)
            if self.supervisor.finished(self):
                self.done = True
                return
            self.base.set_command(np.zeros(6))
            self.periods += 1
            return
        control = self._control(t)
        self.recorder.record_control(self, control)
        self.supervisor.note(self, control)
        self.base.set_command(control.command)
        self.periods += 1

    def _sense(self, t: float, p: np.ndarray, R: np.ndarray) -> tuple[FeedStep, ModelUpdate]:
        """This period's frames and the model's update from them, and the measured target and obstacle."""
        image = self.periods % self.image_every == 0
        predicted = self.prediction(t) if self.prediction is not None else None
        # someone uses the frames: the estimator, the tip correction, or a moving target's measurement
        sees = self.updater.active or (self.tip_bias is not None and self.tip_bias.time_constant_s > 0) \
            or self.target_truth is not None or self.obstacle_truth is not None
        feed = self.feed.step(t, self.plant, image=image and sees, prediction=predicted)
        p_odo, R_odo = self.plant.odometry(p, R)  # what the robot reports (the true pose without odometry noise)
        update = self.updater.step(t, p_odo, R_odo, feed.arrived, capture=image,
                                   before_frames=self.recorder.before_frames)
        if self.tip_bias is not None:
            self._update_bias(feed.arrived)
        if self.target_truth is not None:
            self._measure_target(feed.arrived)
        if self.obstacle_truth is not None:
            self._measure_obstacle(feed.arrived)
        return feed, update

    def _truth(self, t: float, p: np.ndarray, R: np.ndarray) -> tuple[FeedStep, ModelUpdate]:
        """The oracle's period instead of :meth:`_sense`: the model at the true pose with the plant's translation
        at the tip, the tip correction, target and obstacle true; no frames."""
        plant, model = self.plant, self.model
        model.tissue_offset = plant.offset
        update = self.updater.step(t, p, R)
        if self.tip_bias is not None:
            self.tip_bias.bias_m[:] = plant.tip - model.state.tip
        if self.target_truth is not None:
            self.target_m = self.true_target_m(t)
        if self.obstacle_truth is not None:
            self.obstacle_m = np.asarray(self.obstacle_truth(t), float)
        return self.feed.step(t, plant, image=False), update

    def _update_bias(self, frames) -> None:
        """Measured minus model tip at each arrived frame's capture (a late frame against the model of then)."""
        model = self.model
        length = model.needle.length_m
        bias = self.tip_bias
        moved = False
        # a tip farther than TIP_GATE_M from where it is expected is a false detection (as for the cut-end
        # correction): from the model tip where a filter keeps the model on the measurements, and from the model
        # tip plus the correction where none does (that model drifts from the measured tip with the tissue)
        updated = self.updater.estimator is not None
        for frame in frames:
            tip, then = frame.tip(length), self.updater.tip_at(frame.capture_s)
            expected = then if updated or then is None else then + bias.bias_m
            if tip is not None and then is not None and np.linalg.norm(tip - expected) < TIP_GATE_M:
                before = bias.bias_m.copy()
                bias.step(tip, then, model.state.inserted_length_m)
                moved = moved or not np.array_equal(before, bias.bias_m)
        if moved and self.updater.estimator is None:
            self._stretch_offset = tissue_offset_for_tip(model, bias.bias_m)

    def _guard_offset(self, placed: np.ndarray | None, offset_at) -> np.ndarray | None:
        """Where the guard places the model's tissue: with a motion model that forecasts (or the oracle's motion),
        where the forecast puts it one period ahead, when the command has been carried out (the tissue's own
        motion over the period is then in the guard's "now", which the command may not make worse); otherwise
        ``placed`` (:attr:`stretch_offset_m`)."""
        if placed is not None or offset_at is None:
            return placed
        return np.asarray(offset_at(self.period_s), float)

    def _control(self, t: float) -> ControlStep:
        model = self.model
        correction = self.tip_bias.bias_m.copy() if self.tip_bias is not None else None
        aim = self.target_m - (correction if correction is not None else 0.0)
        offset_at = self.plant.motion_ahead(t) if self.oracle else self.updater.offset_forecast(t)
        placed = self.stretch_offset_m
        t0 = time.perf_counter()
        record = self.controller.step(model, aim, self.base.velocity, offset_at, placed, correction, self.obstacle_m)
        ms = 1e3 * (time.perf_counter() - t0)
        limit = self.guard.step(model, record.command, self.base, self._guard_offset(placed, offset_at)) \
            if self.guard is not None else None
        command = limit.command if limit is not None else record.command
        # the controller's own stretch rows count only where they are the safety bound: below it they are
        # its planning choice, and it may then plan to the target depth and miss
        bound_active = (limit is not None and limit.limited) or (record.stretch_limited and self.plans_at_bound)
        return ControlStep(record, limit, command, ms, aim, bound_active)
