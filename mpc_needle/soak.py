"""Soak test: hours of continuous tracking in breathing tissue with periodic dropouts.

The needle is inserted into the phantom (the issue-3 plant: finer
discretisation, drawn K_T, breathing motion the filter does not know) and
then held while the tissue breathes.  The cameras film it every frame; the
:class:`~mpc_needle.faults.FaultInjector` removes all points during periodic
dropouts (and applies any other fault asked for); the frames reach the UKF
through a :class:`~mpc_needle.measurement_timeline.MeasurementTimeline`.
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

import heapq
import math
import os
import resource
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np

from .cameras import StereoTracker
from .codegen import ModelFunctions
from .errors import ParameterError, check_seed
from .estimator_settings import MOTION_MODELS
from .faults import FaultInjector, TrackingFaults
from .measurement_timeline import MeasurementTimeline
from .motion_profiles import PROFILES
from .params import Discretisation
from .phantom import Phantom, PhantomSettings
from .tracking import TrackingSettings, estimator_model, experiment_estimator, load_experiment_functions, \
    process_variance_for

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
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi):
                raise ParameterError(name, v, f"{lo:g} <= {name} <= {hi:g} {unit}", src)
        if self.motion not in PROFILES:
            raise ParameterError("motion", self.motion, " | ".join(PROFILES), src)
        if self.motion_model not in MOTION_MODELS:
            raise ParameterError("motion_model", self.motion_model, " | ".join(MOTION_MODELS), src)
        if not (isinstance(self.drift_windows, int) and 1 <= self.drift_windows):
            raise ParameterError("drift_windows", self.drift_windows, "an integer >= 1", src)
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
        (lateral |estimated - true translation|); ``tip_error_mean_m`` and
        ``tip_error_max_m`` (|model tip - true tip|); ``offset_std_m`` (the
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
        :class:`~mpc_needle.measurement_timeline.TimelineStats` as a dictionary.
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


def run_soak(settings: SoakSettings | None = None,
             functions: tuple[ModelFunctions, ModelFunctions] | None = None,
             on_window: Callable[[int, int], None] | None = None) -> SoakResult:
    """Run a soak test.

    Parameters
    ----------
    settings : SoakSettings, optional
    functions : (ModelFunctions, ModelFunctions), optional
        Estimator and plant functions (see :func:`mpc_needle.tracking.load_experiment_functions`).
    on_window : callable, optional
        Called as ``on_window(done, total)`` after each window (progress).

    Returns
    -------
    SoakResult
    """
    s = settings or SoakSettings()
    t_wall = time.perf_counter()
    if functions is None:
        functions = load_experiment_functions(TrackingSettings(discretisation=s.discretisation, phantom=s.phantom))
    est_funs, plant_funs = functions
    plant = Phantom(replace(s.phantom, motion=s.motion, duration_s=s.duration_s + 1.0), seed=s.seed,
                    functions=plant_funs)
    needle = plant.needle
    model = estimator_model(needle, s.phantom, s.model_stiffness_n_per_m2, s.discretisation, est_funs)
    est = experiment_estimator(model, s.motion_model, process_variance_for(s.frame_rate_hz), s.tracker,
                               s.frame_rate_hz)
    timeline = MeasurementTimeline(est, max_delay_s=max(0.5, 2 * s.faults.max_latency_s))
    injector = FaultInjector(s.faults, s.seed, needle.length_m, plant.model.surface_point, plant.model.surface_normal)
    rng = np.random.default_rng([int(s.seed), 0x50A])
    p0, R = plant.initial_pose()
    direction = R[:, 2]
    dt = 1.0 / s.frame_rate_hz
    frames = int(round(s.duration_s * s.frame_rate_hz))  # frames at 0, dt, ..., duration - dt
    per_window = max(1, int(round(s.window_s * s.frame_rate_hz)))
    n_windows = int(math.ceil(frames / per_window))
    keys = ("end_s", "offset_error_mean_m", "offset_error_max_m", "tip_error_mean_m", "tip_error_max_m", "offset_std_m",
            "rss_mb", "dropout_frames")
    windows = {k: np.zeros(n_windows) for k in keys}
    in_flight: list = []  # heap of (arrival, capture, frame)
    acc_off, acc_tip, max_off, max_tip, drops, count, w = 0.0, 0.0, 0.0, 0.0, 0, 0, 0
    for k in range(frames):
        t = k * dt
        p = p0 + min(t * s.insertion_speed_m_s, s.insertion_depth_m) * direction
        plant.move(t, p, R)
        pts, arcs = s.tracker.step(plant, rng)
        frame = injector.apply(t, pts, arcs)
        drops += len(frame.points_m) == 0
        heapq.heappush(in_flight, (frame.arrival_s, frame.capture_s, k, frame))
        if est.settings.predicts_motion and timeline.time_s is not None:
            model.tissue_offset = timeline.offset_at(t)
        model.update(p, R)
        timeline.record_model(t)
        delivered = False
        while in_flight and in_flight[0][0] <= t + 1e-9:
            _, _, _, f = heapq.heappop(in_flight)
            timeline.receive(f.capture_s, f.points_m, f.arc_lengths_m, arrival_s=t)
            delivered = True
        if delivered:
            model.tissue_offset = timeline.offset_at(t)
            model.refresh()
        e_off = float(np.linalg.norm((model.tissue_offset - plant.offset)[:2]))
        e_tip = float(np.linalg.norm(model.state.tip - plant.model.state.tip))
        if not (math.isfinite(e_off) and math.isfinite(e_tip)):
            raise FloatingPointError(f"soak: non-finite error at t = {t:.3f} s")
        acc_off += e_off
        acc_tip += e_tip
        max_off, max_tip = max(max_off, e_off), max(max_tip, e_tip)
        count += 1
        if count == per_window or k == frames - 1:
            windows["end_s"][w] = t
            windows["offset_error_mean_m"][w], windows["offset_error_max_m"][w] = acc_off / count, max_off
            windows["tip_error_mean_m"][w], windows["tip_error_max_m"][w] = acc_tip / count, max_tip
            windows["offset_std_m"][w] = math.sqrt(float(np.max(np.linalg.eigvalsh(est.offset_covariance()))))
            windows["rss_mb"][w] = resident_memory_mb()
            windows["dropout_frames"][w] = drops
            acc_off, acc_tip, max_off, max_tip, drops, count = 0.0, 0.0, 0.0, 0.0, 0, 0
            w += 1
            if on_window is not None:
                on_window(w, n_windows)
    windows = {k: v[:w] for k, v in windows.items()}
    growth = float(windows["rss_mb"][-1] - windows["rss_mb"][0])
    # drift: first windows after the insertion against the last ones
    first = int(np.searchsorted(windows["end_s"], s.insertion_depth_m / s.insertion_speed_m_s)) + 1
    m = s.drift_windows
    head = windows["offset_error_mean_m"][first:first + m]
    tail = windows["offset_error_mean_m"][-m:]
    drift = float(np.mean(tail) - np.mean(head))
    log = est.log
    log_dict = {"rejected_nonfinite": log.rejected_nonfinite, "rejected_range": log.rejected_range,
                "rejected_gate": log.rejected_gate, "repairs": log.repair_count, "gate_bypasses": log.gate_bypasses,
                "regularisations": log.regularisations, "messages_kept": len(log.repairs)}
    return SoakResult(s, windows, growth, drift, frames, log_dict, timeline.stats().to_dict(),
                      time.perf_counter() - t_wall)
