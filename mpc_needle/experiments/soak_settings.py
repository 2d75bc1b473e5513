"""What ``mpc-needle soak`` runs: hours of tracking in breathing tissue with periodic dropouts.

Kept apart from :mod:`mpc_needle.experiments.soak` (which runs it) so that the command line reads its
defaults without loading the engine.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..errors import ParameterError, check_choice, check_range, check_seed
from ..estimation.settings import MOTION_MODELS
from ..model.params import Discretisation
from ..sim.faults import TrackingFaults
from ..sim.motion_profiles import PROFILES
from ..sim.phantom import PhantomSettings
from ..sim.tracker import StereoTracker

__all__ = ["SoakSettings"]


@dataclass(frozen=True)
class SoakSettings:
    """Settings of a soak run (SI units).

    Attributes
    ----------
    duration_s : float
        Simulated time, s (default one hour).
    seed : int
        Seeds the phantom, the cameras and the faults.
    frame_rate_hz : float
        Camera frame rate and UKF rate, Hz.
    insertion_depth_m, insertion_speed_m_s : float
        The needle is inserted this deep at this speed, then held, m and m/s.
    motion : str
        Phantom motion profile.
    motion_model : str
        The UKF's process model.
    faults : TrackingFaults
        Default: a 5 s dropout every 60 s.
    window_s : float
        Length of a statistics window, s.
    memory_bound_mb : float
        Allowed growth of the resident memory after the first window, MB.
        20 MB: anything kept per frame (a model snapshot is about 10 kB, a frame
        of points 0.5 kB) would grow by 50 MB to 1 GB over the 108 000 frames of
        an hour; 20 MB leaves room for the allocator's and the libraries' own
        caches.
    drift_bound_m : float
        Allowed increase of the mean lateral estimation error between the
        first and the last ``drift_windows`` windows, m.  0.2 mm: below the
        0.25 mm measurement noise and about a third of the steady error of the
        estimate (0.6-0.7 mm against the plant, whose K_T and discretisation
        are not the model's), so a filter that wanders off fails it.
    drift_windows : int
        Windows averaged at each end for the drift check.
    model_stiffness_n_per_m2 : float
        K_T of the estimator's model, N/m².
    discretisation : Discretisation
        The estimator model's resolution.
    phantom : PhantomSettings
        The plant (motion and duration are set from this object's fields).
    tracker : StereoTracker
    """

    duration_s: float = 3600.0
    seed: int = 0
    frame_rate_hz: float = 30.0
    insertion_depth_m: float = 0.06
    insertion_speed_m_s: float = 5e-3
    motion: str = "breathing"
    motion_model: str = "periodic"
    faults: TrackingFaults = field(default_factory=lambda: TrackingFaults(dropout_every_s=60.0, dropout_s=5.0))
    window_s: float = 60.0
    memory_bound_mb: float = 20.0
    drift_bound_m: float = 2e-4
    drift_windows: int = 10
    model_stiffness_n_per_m2: float = 3202.0
    discretisation: Discretisation = field(default_factory=Discretisation)
    phantom: PhantomSettings = field(default_factory=PhantomSettings)
    tracker: StereoTracker = field(default_factory=StereoTracker)

    def __post_init__(self) -> None:
        src = "soak"
        check_seed(self.seed, src)
        for name, lo, hi, unit in (("duration_s", 1.0, 86400.0, "s"), ("frame_rate_hz", 1.0, 1000.0, "Hz"),
                                   ("insertion_depth_m", 0.005, 0.1, "m"), ("insertion_speed_m_s", 1e-4, 0.05, "m/s"),
                                   ("window_s", 0.1, 3600.0, "s"), ("memory_bound_mb", 0.0, 1e5, "MB"),
                                   ("drift_bound_m", 0.0, 0.1, "m")):
            check_range(name, getattr(self, name), lo, hi, src, unit=unit)
        check_choice("motion", self.motion, PROFILES, src)
        check_choice("motion_model", self.motion_model, MOTION_MODELS, src)
        check_range("drift_windows", self.drift_windows, 1, None, src, integer=True)
        if 2 * self.drift_windows * self.window_s > self.duration_s:
            raise ParameterError("duration_s", self.duration_s,
                                 f">= 2 x drift_windows x window_s = {2 * self.drift_windows * self.window_s:g} s", src)

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return asdict(self)
