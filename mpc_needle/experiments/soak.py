"""Soak test: hours of continuous tracking in breathing tissue with periodic dropouts.

The needle is inserted into the phantom (the issue-3 plant: finer
discretisation, drawn K_T, breathing motion the filter does not know) and
then held while the tissue breathes.  The cameras film it every frame; the
:class:`~mpc_needle.sim.faults.FaultInjector` removes all points during periodic
dropouts (and applies any other fault asked for); the frames reach the UKF
through a :class:`~mpc_needle.estimation.timeline.MeasurementTimeline`.
Nothing is stored per frame: per window (default one simulated minute) the
run keeps the mean and maximum of the lateral estimation error and of the
model tip error, the standard deviation of the estimate, and the resident memory.

:func:`run_soak` checks three things and reports them in
:class:`SoakResult`: the run finished (no exception, every number finite);
the resident memory after the first window grew by at most
``memory_bound_mb``; the estimation error did not drift: the mean error of
the last ``drift_windows`` windows exceeds that of the first ones (after
the insertion) by at most ``drift_bound_m``.
"""

from __future__ import annotations

import math
import os
import resource
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..errors import ParameterError, check_choice, check_range, check_seed
from ..estimation.factory import estimator_model, make_updater
from ..estimation.settings import MOTION_MODELS
from ..model.codegen.build import ModelFunctions
from ..model.params import Discretisation
from ..sim.camera_feed import CameraFeed
from ..sim.faults import TrackingFaults
from ..sim.motion_profiles import PROFILES
from ..sim.phantom import Phantom, PhantomSettings
from ..sim.scripted_base import ScriptedInsertion
from ..sim.tracker import StereoTracker
from .blas import one_blas_thread
from .closed_loop import ClosedLoop, Recorder
from .functions import load_experiment_functions

__all__ = ["SoakSettings", "SoakResult", "run_soak", "resident_memory_mb"]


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


@dataclass(frozen=True)
class SoakResult:
    """Figures of a soak run.

    Attributes
    ----------
    settings : SoakSettings
    windows : dict of ndarray
        Per window: ``end_s``; ``offset_error_mean_m`` and ``offset_error_max_m``
        (lateral ‖estimated - true translation‖); ``tip_error_mean_m`` and
        ``tip_error_max_m`` (‖model tip - true tip‖); ``offset_std_m`` (the
        largest standard deviation of the estimated translation at the window
        end, from P); ``rss_mb``; ``dropout_frames`` (frames without points).
    memory_growth_mb : float
        Resident memory at the end minus at the end of the first window, MB.
    drift_m : float
        Mean lateral error of the last ``drift_windows`` windows minus that of the
        first ``drift_windows`` windows after the insertion, m.
    frames : int
    estimator_log : dict
        The estimator's counters (rejections, repairs, gate bypasses, regularisations).
    timeline : dict
        :class:`~mpc_needle.estimation.timeline.TimelineStats` as a dictionary.
    seconds : float
        Wall time, s.
    """

    settings: SoakSettings
    windows: dict
    memory_growth_mb: float
    drift_m: float
    frames: int
    estimator_log: dict
    timeline: dict
    seconds: float

    @property
    def passed(self) -> bool:
        """Finite figures, memory growth and drift within their bounds."""
        s = self.settings
        finite = all(np.all(np.isfinite(v)) for v in self.windows.values())
        return bool(finite and self.memory_growth_mb <= s.memory_bound_mb and self.drift_m <= s.drift_bound_m)

    def summary(self) -> dict:
        """JSON-ready figures (mm, MB, s)."""
        w = self.windows
        s = self.settings
        return {
            "passed": self.passed,
            "simulated_s": s.duration_s, "frames": self.frames, "seconds": round(self.seconds, 1),
            "memory_growth_mb": round(self.memory_growth_mb, 2), "memory_bound_mb": s.memory_bound_mb,
            "rss_mb": [round(float(w["rss_mb"][0]), 1), round(float(w["rss_mb"][-1]), 1)],
            "drift_mm": round(self.drift_m * 1e3, 4), "drift_bound_mm": s.drift_bound_m * 1e3,
            "offset_error_mm": {"mean": round(float(np.mean(w["offset_error_mean_m"][1:])) * 1e3, 4),
                                "worst_window_mean": round(float(np.max(w["offset_error_mean_m"][1:])) * 1e3, 4),
                                "max": round(float(np.max(w["offset_error_max_m"][1:])) * 1e3, 4)},
            "tip_error_mm": {"mean": round(float(np.mean(w["tip_error_mean_m"][1:])) * 1e3, 4),
                             "max": round(float(np.max(w["tip_error_max_m"][1:])) * 1e3, 4)},
            "offset_std_mm": [round(float(np.min(w["offset_std_m"])) * 1e3, 4),
                              round(float(np.max(w["offset_std_m"])) * 1e3, 4)],
            "dropout_frames": int(np.sum(w["dropout_frames"])),
            "estimator_log": self.estimator_log, "timeline": self.timeline,
            "motion": s.motion, "motion_model": s.motion_model, "seed": s.seed,
        }


def resident_memory_mb() -> float:
    """Current resident set size of this process, MB (peak size where /proc is missing)."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Windows(Recorder):
    """Per-window statistics of a soak run (nothing is kept per frame)."""

    KEYS = ("end_s", "offset_error_mean_m", "offset_error_max_m", "tip_error_mean_m", "tip_error_max_m",
            "offset_std_m", "rss_mb", "dropout_frames")

    def __init__(self, frames: int, per_window: int, on_window: Callable[[int, int], None] | None) -> None:
        self.frames, self.per_window, self.on_window = frames, per_window, on_window
        self.n_windows = int(math.ceil(frames / per_window))
        self.windows = {k: np.zeros(self.n_windows) for k in self.KEYS}
        self.done = 0
        self._reset()

    def _reset(self) -> None:
        self.acc_off = self.acc_tip = self.max_off = self.max_tip = 0.0
        self.drops = self.count = 0

    def record_state(self, loop: ClosedLoop, feed, update) -> None:
        t, model, plant = loop.time_s, loop.model, loop.plant
        self.drops += feed.sent is not None and len(feed.sent.points_m) == 0
        e_off = float(np.linalg.norm((model.tissue_offset - plant.offset)[:2]))
        e_tip = float(np.linalg.norm(model.state.tip - plant.model.state.tip))
        if not (math.isfinite(e_off) and math.isfinite(e_tip)):
            raise FloatingPointError(f"soak: non-finite error at t = {t:.3f} s")
        self.acc_off += e_off
        self.acc_tip += e_tip
        self.max_off, self.max_tip = max(self.max_off, e_off), max(self.max_tip, e_tip)
        self.count += 1
        if self.count == self.per_window or loop.periods == self.frames - 1:
            w, win = self.done, self.windows
            win["end_s"][w] = t
            win["offset_error_mean_m"][w], win["offset_error_max_m"][w] = self.acc_off / self.count, self.max_off
            win["tip_error_mean_m"][w], win["tip_error_max_m"][w] = self.acc_tip / self.count, self.max_tip
            cov = loop.updater.estimator.offset_covariance()
            win["offset_std_m"][w] = math.sqrt(float(np.max(np.linalg.eigvalsh(cov))))
            win["rss_mb"][w] = resident_memory_mb()
            win["dropout_frames"][w] = self.drops
            self._reset()
            self.done += 1
            if self.on_window is not None:
                self.on_window(self.done, self.n_windows)


@one_blas_thread
def run_soak(settings: SoakSettings | None = None,
             functions: tuple[ModelFunctions, ModelFunctions] | None = None,
             on_window: Callable[[int, int], None] | None = None) -> SoakResult:
    """Run a soak test.

    Parameters
    ----------
    settings : SoakSettings, optional
    functions : (ModelFunctions, ModelFunctions), optional
        Estimator and plant functions (see :func:`~mpc_needle.experiments.functions.load_experiment_functions`).
    on_window : callable, optional
        Called as ``on_window(done, total)`` after each window (progress).

    Returns
    -------
    SoakResult
    """
    s = settings or SoakSettings()
    t_wall = time.perf_counter()
    est_funs, plant_funs = functions or load_experiment_functions(s)
    plant = Phantom(replace(s.phantom, motion=s.motion, duration_s=s.duration_s + 1.0), seed=s.seed,
                    functions=plant_funs)
    model = estimator_model(plant.needle, s.phantom.tissue, s.phantom.bevel_direction, s.model_stiffness_n_per_m2,
                            s.discretisation, est_funs)
    updater = make_updater(model, ukf=True, motion_model=s.motion_model, rate_hz=s.frame_rate_hz,
                           measurement_std_m=s.tracker.noise_std_m, max_delay_s=max(0.5, 2 * s.faults.max_latency_s))
    dt = 1.0 / s.frame_rate_hz
    base = ScriptedInsertion(*plant.initial_pose(), s.insertion_speed_m_s, s.insertion_depth_m, dt)
    feed = CameraFeed(s.tracker, "soak-camera", s.seed, s.faults, needle_length_m=plant.needle.length_m,
                      surface_point_m=plant.surface_point, surface_normal=plant.surface_normal)
    frames = int(round(s.duration_s * s.frame_rate_hz))  # frames at 0, dt, ..., duration - dt
    stats = _Windows(frames, max(1, int(round(s.window_s * s.frame_rate_hz))), on_window)
    loop = ClosedLoop(base, plant, feed, updater, period_s=dt, recorder=stats)
    for _ in range(frames):
        loop.step()
    windows = {k: v[:stats.done] for k, v in stats.windows.items()}
    growth = float(windows["rss_mb"][-1] - windows["rss_mb"][0])
    # drift: first windows after the insertion against the last ones
    first = int(np.searchsorted(windows["end_s"], s.insertion_depth_m / s.insertion_speed_m_s)) + 1
    m = s.drift_windows
    head = windows["offset_error_mean_m"][first:first + m]
    tail = windows["offset_error_mean_m"][-m:]
    drift = float(np.mean(tail) - np.mean(head))
    return SoakResult(s, windows, growth, drift, frames, updater.estimator.log.counters(),
                      updater.timeline.stats().to_dict(), time.perf_counter() - t_wall)
