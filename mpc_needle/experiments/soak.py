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
from dataclasses import dataclass, replace

import numpy as np

from ..estimation.factory import estimator_model, make_updater
from ..model.codegen.build import ModelFunctions
from ..sim.camera_feed import CameraFeed
from ..sim.phantom import Phantom
from ..sim.scripted_base import ScriptedInsertion
from .blas import one_blas_thread
from .closed_loop import ClosedLoop, Recorder
from .functions import load_experiment_functions
from .soak_settings import SoakSettings

__all__ = ["SoakSettings", "SoakResult", "run_soak", "resident_memory_mb"]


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
