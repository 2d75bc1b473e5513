"""Settings of the tracking experiment (paper Section III-B)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..errors import ParameterError, check_choice, check_range, check_seed
from ..estimation.settings import MOTION_MODELS, process_variance_for
from ..model.params import Discretisation, load_needle
from ..sim.faults import TrackingFaults
from ..sim.image_pipeline import ImagingSettings
from ..sim.phantom import PhantomSettings
from ..sim.tracker import TRACKER_KINDS, StereoTracker
from ..sim.ultrasound_feed import UltrasoundTracking

__all__ = ["TrackingSettings"]


@dataclass(frozen=True)
class TrackingSettings:
    """Settings of the tracking experiment (SI units).

    Attributes
    ----------
    seed : int
        Seeds the phantom (K_T, motion) and the camera noise.
    rates_hz : tuple of float
        Imaging rates of the visual update; each must divide ``frame_rate_hz``.
    frame_rate_hz : float
        Camera frame rate, Hz (the model runs at this rate).
    insertion_speed_m_s, insertion_depth_m : float
        Insertion along the shaft, m/s and m.
    prediction_depth_m : float
        Look-ahead of the prediction error, m of insertion.
    discretisation : Discretisation
        The estimator model's resolution (paper: 1 cm, order 3, 1 mm).
    model_stiffness_n_per_m2 : float
        The estimator model's K_T, N/m² (paper: 3202).
    motion_model : str
        The UKF's process model (see :class:`EstimatorSettings`).
    process_variance_m2 : tuple of (rate_hz, variance_m2) pairs
        σ_w² per imaging rate where the default :func:`process_variance_for`
        should not be used.
    phantom : PhantomSettings
        The plant (its ``duration_s`` is set from the insertion).
    tracker : StereoTracker
        The point tracker (``tracker_kind = "points"``): the plant's points with Gaussian noise.
    tracker_kind : str
        ``"points"`` (the point tracker) or ``"images"`` (rendered stereo images tracked with OpenCV, guided by
        the tracker's own model, see :func:`~mpc_needle.experiments.tracking.record`).
    imaging : ImagingSettings
        The image pipeline (``tracker_kind = "images"``).
    ultrasound : UltrasoundTracking
        The simulated 3-D ultrasound probe and its needle detector (``tracker_kind = "ultrasound"``); its volume
        rate must divide the frame rate (a volume's capture, the middle of its sweep, is a frame).
    snapshot_times_s : tuple of float
        Instants at which the cut paths are saved (paper Fig. 4), s, given
        for a 20 s insertion in [0, 20] and scaled to the actual duration.
    faults : TrackingFaults
        Faults injected into the frames the estimator receives (dropouts,
        outliers, NaN/inf, false detections, latency); none by default.  The
        errors are still taken against the clean measured tip.
    max_delay_s : float
        Frames arriving later than this after their capture are dropped, s.
    """

    seed: int = 0
    rates_hz: tuple[float, ...] = (30.0, 1.0)
    frame_rate_hz: float = 30.0
    insertion_speed_m_s: float = 5e-3
    insertion_depth_m: float = 0.10
    prediction_depth_m: float = 0.01
    discretisation: Discretisation = field(default_factory=Discretisation)
    model_stiffness_n_per_m2: float = 3202.0
    motion_model: str = "random-walk"
    process_variance_m2: tuple[tuple[float, float], ...] = ()
    phantom: PhantomSettings = field(default_factory=PhantomSettings)
    tracker: StereoTracker = field(default_factory=StereoTracker)
    tracker_kind: str = "points"
    imaging: ImagingSettings = field(default_factory=ImagingSettings)
    ultrasound: UltrasoundTracking = field(default_factory=UltrasoundTracking)
    snapshot_times_s: tuple[float, ...] = (0.5, 6.0, 13.0, 18.0)
    faults: TrackingFaults = field(default_factory=TrackingFaults)
    max_delay_s: float = 0.5

    def __post_init__(self) -> None:
        src = "track"
        check_seed(self.seed, src)
        check_range("max_delay_s", self.max_delay_s, 0.0, 10.0, src, unit="s")
        for t in self.snapshot_times_s:
            check_range("snapshot_times_s", t, 0.0, 20.0, src, unit="s (instants of a 20 s insertion)")
        for pair in self.process_variance_m2:
            if len(pair) != 2:
                raise ParameterError("process_variance_m2", pair, "(rate_hz, variance_m2 > 0) pairs", src)
            check_range("process_variance_m2", pair[1], 0.0, None, src, unit="m²", low_open=True)
        check_range("frame_rate_hz", self.frame_rate_hz, 1.0, 1000.0, src, unit="Hz")
        if not self.rates_hz:
            raise ParameterError("rates_hz", self.rates_hz, "at least one imaging rate", src)
        for r in self.rates_hz:
            check_range("rates_hz", r, 0.0, self.frame_rate_hz, src, unit="Hz", low_open=True)
            ratio = self.frame_rate_hz / r
            if not abs(ratio - round(ratio)) < 1e-9:
                raise ParameterError("rates_hz", r, f"a rate that divides the frame rate {self.frame_rate_hz:g} Hz",
                                     src)
        check_range("insertion_speed_m_s", self.insertion_speed_m_s, 1e-4, 0.05, src, unit="m/s")
        length = load_needle(self.phantom.needle).length_m
        check_range("insertion_depth_m", self.insertion_depth_m, 0.005, 0.95 * length, src,
                    unit="m (95 % of the needle)")
        check_range("prediction_depth_m", self.prediction_depth_m, 0.0, self.insertion_depth_m, src,
                    unit="m (less than the insertion depth)", low_open=True, high_open=True)
        check_choice("motion_model", self.motion_model, MOTION_MODELS, src)
        check_choice("tracker_kind", self.tracker_kind, TRACKER_KINDS, src)
        if self.tracker_kind == "ultrasound":
            if self.faults.active:  # the fault injector corrupts camera frames; a volume has its own failures
                raise ParameterError("faults", "active", 'none with tracker_kind = "ultrasound"', src)
            ratio = self.frame_rate_hz / self.ultrasound.scanner.probe.volume_rate_hz
            if not abs(ratio - round(ratio)) < 1e-9:
                raise ParameterError("volume_rate_hz", self.ultrasound.scanner.probe.volume_rate_hz,
                                     f"a volume rate dividing the frame rate {self.frame_rate_hz:g} Hz", src)

    @property
    def frames(self) -> int:
        """Number of frame intervals of the insertion."""
        return int(round(self.insertion_depth_m / self.insertion_speed_m_s * self.frame_rate_hz))

    def variance_at(self, rate_hz: float) -> float:
        """σ_w² (m²) used at an imaging rate."""
        for rate, var in self.process_variance_m2:
            if rate == rate_hz:
                return float(var)
        return process_variance_for(rate_hz)

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        d = asdict(self)
        d["discretisation"] = asdict(self.discretisation)
        return d
