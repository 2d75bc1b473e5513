"""Settings of a closed-loop targeting run, and the declaration of their ranges.

:data:`TARGETING_FIELDS` declares the range, unit and meaning of every
user-facing scalar setting once.  :class:`TargetingSettings` checks itself
against it, and the scenario files (:mod:`mpc_needle.experiments.scenario`)
and the ``[fixed]`` table of sweep files (:mod:`mpc_needle.experiments.sweep_spec`)
are validated with the same fields.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..control.predictive import PredictiveSettings
from ..control.reactive import ReactiveSettings
from ..errors import ParameterError, check_seed
from ..estimation.settings import MOTION_MODELS
from ..estimation.tissue_point import MAX_WINDOW_S
from ..io.schema import Field, check_fields
from ..model.params import KT_MAX, Discretisation, load_needle
from ..model.tissue_stretch import lateral_basis
from ..sim.faults import TrackingFaults
from ..sim.image_pipeline import ImagingSettings
from ..sim.motion_profiles import PROFILES
from ..sim.phantom import PhantomSettings
from ..sim.tracker import TRACKER_KINDS, StereoTracker
from ..sim.ultrasound_feed import UltrasoundTracking

__all__ = ["CONTROLLERS", "TARGETING_FIELDS", "TargetingSettings"]

CONTROLLERS = ("reactive", "predictive")

#: The user-facing scalar settings of :class:`TargetingSettings`: ranges declared once, used by the class's
#: own checks, by scenario files and by the ``[fixed]`` table of sweeps.
TARGETING_FIELDS: tuple[Field, ...] = (
    Field("controller", "str", choices=CONTROLLERS, doc="base velocity controller"),
    Field("tracker_kind", "str", choices=TRACKER_KINDS,
          doc="points: the plant's points with Gaussian noise; images: rendered stereo images tracked with OpenCV; "
              "ultrasound: simulated 3-D ultrasound volumes at rate_hz, the needle detected in the predicted region"),
    Field("ukf", "bool", doc="update the model's tissue translation with the UKF"),
    Field("rate_hz", "float", minimum=0.0, exclusive_minimum=True, maximum=1000.0, unit="Hz",
          doc="imaging rate; must divide control_rate_hz"),
    Field("motion", "str", choices=PROFILES, doc="phantom motion profile"),
    Field("seed", "int", minimum=0, maximum=2 ** 63, exclusive_maximum=True,
          doc="seed of the phantom and the camera noise"),
    Field("control_rate_hz", "float", minimum=1.0, maximum=1000.0, unit="Hz", doc="controller and camera frame rate"),
    Field("target_depth_m", "float", minimum=0.01, maximum=0.45, unit="m",
          doc="target depth below the surface; also at most 0.9 x the needle length"),
    Field("target_lateral_m", "float", minimum=0.0, maximum=0.03, unit="m",
          doc="target distance from the initial needle axis"),
    Field("target_azimuth_deg", "float", minimum=-360.0, maximum=360.0, unit="deg",
          doc="direction of the target from the axis, from world +x"),
    Field("robot", "str", doc="robot parameter file (shipped name or .toml path)"),
    Field("motion_model", "str", choices=MOTION_MODELS, doc="UKF process model"),
    Field("model_stiffness_n_per_m2", "float", minimum=0.0, exclusive_minimum=True, maximum=KT_MAX, unit="N/m²",
          doc="K_T of the estimator's model (paper: 3202)"),
    Field("tip_bias_time_s", "float", minimum=0.0, maximum=100.0, unit="s",
          doc="time constant of the visual tip correction (with or without the UKF); 0 disables it"),
    Field("time_limit_factor", "float", minimum=1.0, maximum=10.0,
          doc="the run stops after this many times the nominal insertion time"),
    Field("max_stretch_m", "float", minimum=1e-4, maximum=0.1, unit="m",
          doc="tissue-safety bound on the model's lateral stretch (the stretch guard)"),
    Field("unreachable_after_s", "float", minimum=0.1, maximum=1000.0, unit="s",
          doc="the run ends as unreachable once the bound has held the controller back this long"),
    Field("max_delay_s", "float", minimum=0.0, maximum=10.0, unit="s",
          doc="frames arriving later than this after their capture are dropped"),
    Field("image_latency_s", "float", minimum=0.0, maximum=1.0, unit="s",
          doc="time from capture until a tracked frame reaches the estimator and the controller, beyond the "
              "image tracker's own processing (a slow imaging chain)"),
    Field("scenario", "str", doc="name of the scenario (the file's stem when loaded from a scenario file)"),
    Field("obstacle_radius_m", "float", minimum=0.0, maximum=0.02, unit="m",
          doc="radius of a spherical obstacle (a vessel) the needle must not come near; 0: none"),
    Field("obstacle_depth_m", "float", minimum=0.0, maximum=0.2, unit="m",
          doc="depth of the obstacle's centre below the surface (at rest; it moves with the tissue)"),
    Field("obstacle_lateral_m", "float", minimum=0.0, maximum=0.03, unit="m",
          doc="distance of the obstacle's centre from the initial needle axis, toward the target's azimuth"),
    Field("obstacle_clearance_m", "float", minimum=0.0, maximum=0.01, unit="m",
          doc="clearance the whole inserted needle must keep from the obstacle's surface"),
    Field("tissue_point_window_s", "float", minimum=0.0, maximum=MAX_WINDOW_S, unit="s",
          doc="with the UKF, a moving target's and an obstacle's detections captured within this many seconds of "
              "the newest are averaged in the estimated tissue frame; 0: the newest detection, held"),
    Field("target_moves", "bool",
          doc="the target is a point of the tissue and moves with the plant's displacement field (a lesion moving "
              "with the organ), measured at each image frame; false: fixed in space"),
    Field("oracle", "bool",
          doc="the oracle floor: the controller and the guard get the plant's truth (its tissue translation and "
              "future motion, the true tip, target and obstacle) instead of sensing; no UKF, no images"),
)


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
        Time constant (s) of the low-pass estimate of the measured-minus-model
        tip offset, which the controllers remove from the target, with or
        without the UKF: the tip velocity then points from the measured tip
        (visual feedback, paper eq. 14; :class:`~mpc_needle.control.tip_bias.TipBias`).
        0 disables it, and the controllers then see the model alone.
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
        ``stretch_bound_m`` (``obstacle_stretch_bound_m``, 5 mm, with an
        obstacle).
    unreachable_after_s : float
        The run ends as "target unreachable within the tissue-stretch bound"
        once, for this long without a break, the bound held the controller
        back (the guard changed the command, or the predictive controller's
        stretch constraints were active in its plan while planning at the
        safety bound itself, not below it) while the predicted miss
        (the MPC's predicted error at the target depth; for the reactive law
        the distance from the target to the model tip's axis) stayed above
        the 1 mm reach tolerance or the guard had to stop the robot, s.
    discretisation : Discretisation
        Estimator model resolution.
    phantom : PhantomSettings
        The plant (motion is taken from ``motion``).
    tracker : StereoTracker
        The point tracker (``tracker_kind = "points"``).
    tracker_kind : str
        ``"points"`` or ``"images"``: rendered stereo images tracked with the lab calibration, searching where
        the UKF predicts the needle (the whole images without the UKF); a frame reaches the estimator one camera
        period after capture.
    imaging : ImagingSettings
        The image pipeline (``tracker_kind = "images"``).
    ultrasound : UltrasoundTracking
        The simulated 3-D ultrasound probe and its detector (``tracker_kind = "ultrasound"``); its volume rate is
        ``rate_hz`` (the probe's own setting is replaced), and a volume arrives half a volume period plus the
        probe's latency after its capture (the middle of its sweep), which must be within ``max_delay_s``.
    faults : TrackingFaults
        Faults injected into the frames the estimator receives (dropouts,
        outliers, NaN/inf, false detections, latency); none by default.  The
        recorded measured tip is the clean one.
    max_delay_s : float
        Frames arriving later than this after their capture are dropped, s.
    image_latency_s : float
        Time from capture until a tracked frame arrives, s, beyond the image tracker's own processing (one
        camera period; none for the point tracker).  At most ``max_delay_s``.
    scenario : str
        The scenario's name ("" for none): the stem of the scenario file it was loaded from.
    obstacle_radius_m, obstacle_depth_m, obstacle_lateral_m : float
        A spherical obstacle (a vessel), m: radius (0: none), depth of its centre below the surface and distance
        from the initial needle axis toward ``target_azimuth_deg``, at rest; it moves with the tissue.
    obstacle_clearance_m : float
        Clearance from the obstacle's surface that the needle's surface must keep along its whole inserted
        length, m (0.5 mm); every control period below it counts as a violation.
    target_moves : bool
        The target is a point of the tissue: it moves with the plant's displacement field at its depth (a lesion
        moving with the organ).  The controllers see it as the tracker would: measured at each image frame (with
        the point tracker's noise, arriving with the frame), and at its rest position before the first frame;
        see ``tissue_point_window_s``.  The targeting error is taken against its true position at the end.
    tissue_point_window_s : float
        With the UKF, a moving target's and an obstacle's detections captured within this many seconds of the
        newest capture are averaged in the tissue frame of the UKF's estimate, and the average is placed with
        the translation estimated each control period
        (:class:`~mpc_needle.estimation.tissue_point.TissuePointTrack`): the detection noise falls as 1/√n with
        the n frames averaged, while the estimate's drift over the window is not taken out.  A detection that
        arrives after a later-captured one is not used.  0 (the default, and any run without the UKF): the
        newest detection, held until the next.  The suite's ``breathing-embedded`` and ``obstacle`` files set
        5 s (``docs/notes/2026-12-25-tuned-defaults.md`` says how it was chosen).
    oracle : bool
        The oracle floor of a scenario (issue 28, rule 2): the same controller and guard, given the truth
        instead of what sensing gives.  Every period the estimator's model takes the plant's tissue translation
        at the true tip (:attr:`~mpc_needle.sim.phantom.Phantom.offset`) and the true base pose, the tip
        correction is the true tip minus the model tip, the target and the obstacle are where they truly are,
        and the controller's forecast is the plant's own motion ahead
        (:meth:`~mpc_needle.sim.phantom.Phantom.motion_ahead`).  Nothing is measured: ``ukf``,
        ``tracker_kind`` and the faults are ignored.  What is left is the model's error (it is not the plant)
        and the controller's own.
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
    faults: TrackingFaults = field(default_factory=TrackingFaults)
    max_delay_s: float = 0.5
    tracker_kind: str = "points"
    imaging: ImagingSettings = field(default_factory=ImagingSettings)
    ultrasound: UltrasoundTracking = field(default_factory=UltrasoundTracking)
    image_latency_s: float = 0.0
    scenario: str = ""
    obstacle_radius_m: float = 0.0
    obstacle_depth_m: float = 0.04
    obstacle_lateral_m: float = 0.002
    obstacle_clearance_m: float = 5e-4
    target_moves: bool = False
    tissue_point_window_s: float = 0.0
    oracle: bool = False

    def __post_init__(self) -> None:
        src = "target"
        check_seed(self.seed, src)
        check_fields(self, TARGETING_FIELDS, src)
        ratio = self.control_rate_hz / self.rate_hz
        if not (ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ParameterError("rate_hz", self.rate_hz, f"an imaging rate dividing {self.control_rate_hz:g} Hz",
                                 src)
        processing = 1.0 / self.control_rate_hz if self.tracker_kind == "images" else 0.0
        if self.image_latency_s + processing > self.max_delay_s:
            raise ParameterError("image_latency_s", self.image_latency_s,
                                 f"at most max_delay_s - {processing:.3g} s (the tracker's own processing) = "
                                 f"{self.max_delay_s - processing:.3g} s: later frames are dropped", src)
        if self.tracker_kind == "ultrasound":
            if self.faults.active:  # the fault injector corrupts camera frames; a volume has its own failures
                raise ParameterError("faults", "active", 'none with tracker_kind = "ultrasound"', src)
            late = 0.5 / self.rate_hz + self.ultrasound.scanner.probe.latency_s
            if late > self.max_delay_s:
                raise ParameterError("rate_hz", self.rate_hz, f"a volume rate whose half period plus the probe's "
                                     f"latency ({self.ultrasound.scanner.probe.latency_s:g} s) is within "
                                     f"max_delay_s = {self.max_delay_s:g} s", src)
        length = load_needle(self.phantom.needle).length_m
        if not self.target_depth_m <= 0.9 * length:
            raise ParameterError("target_depth_m", self.target_depth_m, f"0.01 <= depth <= {0.9 * length:.3g} m "
                                 "(90 % of the needle)", src)

    @property
    def nominal_duration_s(self) -> float:
        """Insertion time to the target depth at the nominal speed, s."""
        return self.target_depth_m / self.reactive.tip_speed_m_s

    @property
    def image_every(self) -> int:
        """Control periods per image frame."""
        return int(round(self.control_rate_hz / self.rate_hz))

    def obstacle_centre(self, surface_point: np.ndarray, surface_normal: np.ndarray) -> np.ndarray | None:
        """Centre of the obstacle at rest (m, world), placed like the target (see :meth:`target_position`) at
        ``obstacle_depth_m`` and ``obstacle_lateral_m``, or None without one."""
        if self.obstacle_radius_m <= 0.0:
            return None
        return self._placed(self.obstacle_depth_m, self.obstacle_lateral_m, surface_point, surface_normal)

    def target_position(self, surface_point: np.ndarray, surface_normal: np.ndarray) -> np.ndarray:
        """Target position (m, world): ``target_depth_m`` along the normal below the surface point and
        ``target_lateral_m`` toward ``target_azimuth_deg`` in the surface plane (0° = world +x for a
        z-normal surface)."""
        return self._placed(self.target_depth_m, self.target_lateral_m, surface_point, surface_normal)

    def _placed(self, depth_m: float, lateral_m: float, surface_point: np.ndarray,
                surface_normal: np.ndarray) -> np.ndarray:
        a = math.radians(self.target_azimuth_deg)
        n = np.asarray(surface_normal, float) / np.linalg.norm(surface_normal)
        e1, e2 = lateral_basis(n)
        return (np.asarray(surface_point, float) + depth_m * n
                + lateral_m * (math.cos(a) * e1 + math.sin(a) * e2))

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return asdict(self)
