"""The tracking experiment on a recording: a user's own set-up, or a simulated run saved with its images.

:func:`replay_recording` runs the image tracker (guided by its own case-5 model, exactly as in a simulated
run) over the recorded frames with the recorded odometry, then the five update cases on the tracked frames.
The errors are the paper's that need no ground truth: the tip position error and the 1 cm prediction error
against the tracked tip.  Replaying a recording saved from a simulated run gives the live run's estimates.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ParameterError
from ..model.codegen.build import ModelFunctions
from ..model.params import load_needle
from ..sim.frames import Frame, FrameQueue
from ..sim.phantom import PhantomSettings
from ..vision.image_tracker import ImageTracker
from ..vision.recording import load_recording
from .functions import load_experiment_functions
from .tracking import _guide, _prediction, run_case
from .tracking_result import Recording, TrackingResult
from .tracking_settings import TrackingSettings

__all__ = ["replay_recording"]

#: Largest rotation of the base over a recording the tracking experiment accepts, rad (it inserts along the
#: shaft; the cases take one base rotation).
MAX_ROTATION_RAD = 1e-6


def replay_recording(root: str | Path, settings: TrackingSettings | None = None, cases=(1, 2, 3, 4, 5),
                     functions: tuple[ModelFunctions, ModelFunctions] | None = None) -> TrackingResult:
    """Track a recording's images and run the update cases on them.

    Parameters
    ----------
    root : path
        The recording folder (:mod:`mpc_needle.vision.recording`).
    settings : TrackingSettings, optional
        Rates, motion model and estimator settings; the needle, tissue, frame rate and insertion come from the
        recording.
    cases : iterable of int
    functions : (ModelFunctions, ModelFunctions), optional

    Returns
    -------
    TrackingResult
        With the truth unknown (NaN), no phantom draw and the tracker's own statistics (no errors against a
        truth).
    """
    t0 = time.perf_counter()
    rec = load_recording(root)
    needle = load_needle(rec.needle)
    R = rec.rotations[0]
    turn = np.arccos(np.clip((np.einsum("kij,ij->k", rec.rotations, R) - 1.0) / 2.0, -1.0, 1.0))
    if np.any(turn > MAX_ROTATION_RAD):
        k = int(np.argmax(turn > MAX_ROTATION_RAD))
        raise ParameterError("rotation", f"{turn[k]:.3g} rad from the first pose",
                             "a constant base rotation (the tracking experiment inserts along the shaft)",
                             f"{rec.root / 'poses.csv'} row {k + 2}")
    depth = float((rec.positions_m[-1] - rec.positions_m[0]) @ R[:, 2])
    duration = float(rec.times_s[-1] - rec.times_s[0])
    s = settings or TrackingSettings()
    speed = depth / duration if duration > 0 else s.insertion_speed_m_s
    s = replace(s, frame_rate_hz=rec.frame_rate_hz, insertion_speed_m_s=speed, insertion_depth_m=depth,
                phantom=PhantomSettings(needle=rec.needle, tissue=rec.tissue), tracker_kind="images")
    est_funs = functions[0] if functions else load_experiment_functions(s)[0]
    tracker = ImageTracker(rec.rig, needle.length_m, rec.surface_point_m, rec.surface_normal, s.imaging.tracker)
    guide = _guide(s, est_funs)
    queue = FrameQueue()
    period = 1.0 / rec.frame_rate_hz
    n = len(rec)
    pts_all, arcs_all, arrivals = [], [], np.zeros(n)
    meas_tip = np.full((n, 3), np.nan)
    found = fallbacks = 0
    frame_ms = []
    for k in range(n):
        t = float(rec.times_s[k])
        guide.step(t, rec.positions_m[k], rec.rotations[k], queue.step(t))
        res = tracker.track(*rec.images(k), _prediction(guide, t))
        frame_ms.append(res.ms)
        fallbacks += res.fallbacks
        if res.needle is not None and len(res.needle.points_m):
            pts, arcs = res.needle.points_m, res.needle.arc_lengths_m
            found += 1
            meas_tip[k] = pts[0]
        else:
            pts, arcs = np.zeros((0, 3)), np.zeros(0)
        # processed while the next frame is exposed, as in a simulated run
        queue.push(Frame(t, t + period, pts, arcs))
        pts_all.append(pts)
        arcs_all.append(arcs)
        arrivals[k] = t + period
    good = np.flatnonzero(np.all(np.isfinite(meas_tip), axis=1))
    if len(good) == 0:
        raise ParameterError("recording", str(rec.root), "frames in which the needle is found")
    for k in range(n):  # a frame without a tracked tip keeps the last one (the first found, before it)
        if not np.all(np.isfinite(meas_tip[k])):
            meas_tip[k] = meas_tip[good[good < k][-1]] if np.any(good < k) else meas_tip[good[0]]
    unknown = np.full((n, 3), np.nan)
    recording = Recording(rec.times_s - rec.times_s[0], rec.positions_m, R, unknown, unknown, meas_tip,
                          tuple(pts_all), tuple(arcs_all), np.zeros(0, int), (), (), arrivals - rec.times_s[0])
    runs = {}
    for case in cases:
        rates = s.rates_hz[:1] if case in (1, 2) else s.rates_hz
        for r in rates:
            run = run_case(case, r, recording, s, est_funs)
            for rr in (s.rates_hz if case in (1, 2) else (r,)):
                runs[(case, rr)] = replace(run, rate_hz=float(rr))
    tracker_stats = {"kind": "images", "recording": str(rec.root), "frames": n, "detection_rate": found / n,
                     "full_frame_fallbacks": int(fallbacks),
                     "frame_ms": {"median": float(np.median(frame_ms)), "p95": float(np.percentile(frame_ms, 95))},
                     "calibration_rms_px": rec.calibration_rms_px}
    return TrackingResult(s, None, recording, runs, time.perf_counter() - t0, tracker_stats)
