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
from ..vision.recording import load_points, load_recording
from .blas import one_blas_thread
from .functions import load_experiment_functions
from .image_guidance import predicted_needle, tracker_guide
from .tracking import carry_tips, run_case
from .tracking_result import Recording, TrackingResult
from .tracking_settings import TrackingSettings

__all__ = ["replay_points", "replay_recording", "replay_ultrasound"]

#: Largest rotation of the base over a recording the tracking experiment accepts, rad (it inserts along the
#: shaft; the cases take one base rotation).
MAX_ROTATION_RAD = 1e-6


@one_blas_thread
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
    s, R = _settings(settings, rec.times_s, rec.positions_m, rec.rotations, rec.needle, rec.tissue,
                     rec.frame_rate_hz, rec.root / "poses.csv")
    est_funs = functions[0] if functions else load_experiment_functions(s)[0]
    tracker = ImageTracker(rec.rig, needle.length_m, rec.surface_point_m, rec.surface_normal, s.imaging.tracker)
    guide = tracker_guide(s, est_funs)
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
        res = tracker.track(*rec.images(k), predicted_needle(guide, t))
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
    recording = _recording(rec.times_s, rec.positions_m, R, meas_tip, pts_all, arcs_all, arrivals, str(rec.root))
    runs = _cases(recording, s, cases, est_funs)
    tracker_stats = {"kind": "images", "recording": str(rec.root), "frames": n, "detection_rate": found / n,
                     "full_frame_fallbacks": int(fallbacks),
                     "frame_ms": {"median": float(np.median(frame_ms)), "p95": float(np.percentile(frame_ms, 95))},
                     "calibration_rms_px": rec.calibration_rms_px}
    return TrackingResult(s, None, recording, runs, time.perf_counter() - t0, tracker_stats)


@one_blas_thread
def replay_points(path: str | Path, settings: TrackingSettings | None = None, cases=(1, 2, 3, 4, 5),
                  functions: tuple[ModelFunctions, ModelFunctions] | None = None) -> TrackingResult:
    """The update cases on needle points tracked by another system (:func:`~mpc_needle.vision.recording.load_points`:
    ``FILE.csv`` with ``poses.csv`` and ``recording.toml`` beside it).  The frames reach the estimators at their
    capture times (the other system's latency is not known); the measured tip of a frame is its ``tip`` row."""
    t0 = time.perf_counter()
    pr = load_points(path)
    s, R = _settings(settings, pr.times_s, pr.positions_m, pr.rotations, pr.needle, pr.tissue, pr.frame_rate_hz,
                     Path(path).parent / "poses.csv", kind="points")
    est_funs = functions[0] if functions else load_experiment_functions(s)[0]
    L = load_needle(pr.needle).length_m
    meas_tip = np.full((len(pr.times_s), 3), np.nan)
    for k, (p, a) in enumerate(zip(pr.points_m, pr.arc_lengths_m)):
        if len(a) and a[0] >= L - 1e-9:
            meas_tip[k] = p[0]
    recording = _recording(pr.times_s, pr.positions_m, R, meas_tip, list(pr.points_m), list(pr.arc_lengths_m),
                           pr.times_s.copy(), str(path))
    runs = _cases(recording, s, cases, est_funs)
    stats = {"kind": "points", "recording": str(path), "frames": len(pr.times_s),
             "detection_rate": float(np.mean([len(a) > 0 for a in pr.arc_lengths_m]))}
    return TrackingResult(s, None, recording, runs, time.perf_counter() - t0, stats)


@one_blas_thread
def replay_ultrasound(root: str | Path, settings: TrackingSettings | None = None, cases=(1, 2, 3, 4, 5),
                      functions: tuple[ModelFunctions, ModelFunctions] | None = None,
                      rates_hz: tuple[float, ...] | None = None) -> TrackingResult:
    """Detect the needle in a recorded sequence of tracked ultrasound volumes and run the update cases on it.

    The folder holds ``recording.toml`` and ``poses.csv`` as a camera recording does
    (:mod:`mpc_needle.vision.recording`; ``frame_rate_hz`` is the poses' rate) and ``volumes/``, the tracked
    volumes in the PLUS convention (:mod:`mpc_needle.ultrasound.volume_file`).  Each volume's timestamp must be
    one of the poses' times.  The detector, guided by its own case-5 model at the volume rate as in a simulated
    run, searches each volume when it arrives (its recorded arrival time, or the end of its sweep).

    Parameters
    ----------
    root : path
    settings : TrackingSettings, optional
        Rates, motion model, estimator and detector settings (``ultrasound``); the needle, tissue, pose rate and
        insertion come from the recording, and the volume rate from the volumes' timestamps.
    cases : iterable of int
    functions : (ModelFunctions, ModelFunctions), optional
    rates_hz : tuple of float, optional
        The update cases' rates, Hz (default: the volume rate).

    Returns
    -------
    TrackingResult
        With the truth unknown, no phantom draw, and the detector's counts (no errors against a truth).
    """
    from ..ultrasound.tracker import VolumeTracker
    from ..ultrasound.volume_file import read_sequence
    from ..vision.recording import read_poses, read_recording_meta

    t0 = time.perf_counter()
    root = Path(root)
    if not root.is_dir():
        raise ParameterError("recording", str(root), "an existing ultrasound recording folder")
    meta, surface_point, surface_normal = read_recording_meta(root)
    times, positions, rotations = read_poses(root, None)
    volumes = read_sequence(root / "volumes")
    stamps = np.array([v.capture_s for v in volumes])
    index = np.searchsorted(times, stamps - 1e-9)
    for v, i in zip(volumes, index):
        if i >= len(times) or abs(times[i] - v.capture_s) > 1e-6:
            raise ParameterError("Seq_Frame0000_Timestamp", v.capture_s, "one of the poses' times (poses.csv)",
                                 str(root / "volumes"))
    fps = float(meta["frame_rate_hz"])
    per = max(1, int(round(float(np.median(np.diff(stamps))) * fps))) if len(stamps) > 1 else int(round(fps))
    rate = fps / per  # volumes every ``per`` poses
    base = settings or TrackingSettings()
    scanner = replace(base.ultrasound.scanner, probe=replace(base.ultrasound.scanner.probe, volume_rate_hz=rate))
    base = replace(base, tracker_kind="ultrasound", ultrasound=replace(base.ultrasound, scanner=scanner),
                   rates_hz=tuple(rates_hz) if rates_hz else (rate,))
    s, R = _settings(base, times, positions, rotations, meta["needle"], meta["tissue"], fps, root / "poses.csv",
                     kind="ultrasound")
    est_funs = functions[0] if functions else load_experiment_functions(s)[0]
    L = load_needle(meta["needle"]).length_m
    guide = tracker_guide(s, est_funs)
    tracker = VolumeTracker(s.ultrasound.tracker, L, rotations[0][:, 2], surface_point, surface_normal,
                            np.random.default_rng(0))
    queue = FrameQueue()
    n = len(times)
    pts_all = [np.zeros((0, 3))] * n
    arcs_all = [np.zeros(0)] * n
    covs_all = [np.zeros((0, 3, 3))] * n
    arrivals = times.copy()
    meas_tip = np.full((n, 3), np.nan)
    pending = list(zip(index, volumes))
    found, ms = 0, []
    for k in range(n):
        t = float(times[k])
        guide.step(t, positions[k], rotations[k], queue.step(t))
        # a volume exists once its last slice is imaged (as in a simulated run, within half a pose period)
        while pending and _sweep_end(pending[0][1]) <= t + 0.5 / fps + 1e-9:
            kc, vol = pending.pop(0)
            step = tracker.track(vol, predicted_needle(guide, t, prior=True))
            det = step.detection
            if step.searched:
                ms.append(det.ms)
            if det.found:
                found += 1
                pts_all[kc], arcs_all[kc], covs_all[kc] = det.points_m, det.arc_lengths_m, det.covariances_m2
                meas_tip[kc] = det.tip_m
            arrivals[kc] = max(vol.arrival_s, t)
            queue.push(Frame(float(times[kc]), arrivals[kc], pts_all[kc], arcs_all[kc], covs_all[kc]))
    recording = _recording(times, positions, R, meas_tip, pts_all, arcs_all, arrivals, str(root), covs_all)
    runs = _cases(recording, s, cases, est_funs)
    searched = len(ms)
    stats = {"kind": "ultrasound", "recording": str(root), "volumes": len(volumes), "searched": searched,
             "found_rate": found / searched if searched else None, "gated": int(tracker.gated),
             "detect_ms": float(np.median(ms)) if ms else None, "volume_rate_hz": rate}
    return TrackingResult(s, None, recording, runs, time.perf_counter() - t0, stats)


def _sweep_end(volume) -> float:
    """When a volume's sweep ended, s: its last slice's time plus half a slice period."""
    ts = volume.slice_times_s
    return float(ts[-1] + (0.5 * (ts[-1] - ts[0]) / (len(ts) - 1) if len(ts) > 1 else 0.0))


def _settings(settings, times, positions, rotations, needle, tissue, rate_hz, poses_file, kind: str = "images"):
    """The tracking settings of a recording (its needle, tissue, frame rate and insertion) and its base rotation,
    which must stay constant."""
    R = rotations[0]
    turn = np.arccos(np.clip((np.einsum("kij,ij->k", rotations, R) - 1.0) / 2.0, -1.0, 1.0))
    if np.any(turn > MAX_ROTATION_RAD):
        k = int(np.argmax(turn > MAX_ROTATION_RAD))
        raise ParameterError("rotation", f"{turn[k]:.3g} rad from the first pose",
                             "a constant base rotation (the tracking experiment inserts along the shaft)",
                             f"{poses_file} row {k + 2}")
    depth = float((positions[-1] - positions[0]) @ R[:, 2])
    duration = float(times[-1] - times[0])
    s = settings or TrackingSettings()
    speed = depth / duration if duration > 0 else s.insertion_speed_m_s
    s = replace(s, frame_rate_hz=rate_hz, insertion_speed_m_s=speed, insertion_depth_m=depth,
                phantom=PhantomSettings(needle=needle, tissue=tissue), tracker_kind=kind)
    return s, R


def _recording(times, positions, R, meas_tip, pts_all, arcs_all, arrivals, source: str, covs_all=()) -> Recording:
    """A :class:`Recording` without truth; frames without a tracked tip keep the last one (the first, before it)."""
    if not np.any(np.all(np.isfinite(meas_tip), axis=1)):
        raise ParameterError("recording", source, "frames in which the needle tip is tracked")
    meas_tip = carry_tips(meas_tip)
    unknown = np.full(meas_tip.shape, np.nan)
    t0 = times[0]
    return Recording(times - t0, positions, R, unknown, unknown, meas_tip, tuple(pts_all), tuple(arcs_all),
                     np.zeros(0, int), (), (), np.asarray(arrivals) - t0, tuple(covs_all))


def _cases(recording: Recording, s: TrackingSettings, cases, est_funs) -> dict:
    """Cases 1 and 2 once (reported for every rate), the others at each rate, as :func:`run_tracking`."""
    runs = {}
    for case in cases:
        for r in (s.rates_hz[:1] if case in (1, 2) else s.rates_hz):
            run = run_case(case, r, recording, s, est_funs)
            for rr in (s.rates_hz if case in (1, 2) else (r,)):
                runs[(case, rr)] = replace(run, rate_hz=float(rr))
    return runs
