"""The tracking experiment of the paper's Section III-B, on the simulated phantom.

A ``chiba-22g`` needle is inserted along its shaft at 5 mm/s over 10 cm into
a moving :class:`~mpc_needle.sim.phantom.Phantom`.  Two orthogonal cameras
track points along the needle at 30 frames/s (:func:`record`).  Five
model-update cases then run on the same recorded frames (:func:`run_case`):

1. straight rigid needle at the odometry pose;
2. flexible model, cut path extended from the model tip, no visual update;
3. as 2, with the cut-path end moved to the measured tip;
4. as 2, with the UKF tissue-motion update;
5. as 3, with the UKF.

Cases 2-5 update their model with the same
:class:`~mpc_needle.estimation.model_updater.ModelUpdater` as the closed-loop
experiments, fed by the same :class:`~mpc_needle.sim.frames.FrameQueue`
(frames arrive after their latency, in arrival order).  At an imaging rate
below the frame rate (1 Hz: one frame in 30) the visual updates use only
those frames; the model still runs every frame, predicting.

Errors (both against the *measured* tip, as in the paper; the error against
the true tip is recorded too):

* position error, every frame: model tip vs measured tip;
* 1 cm prediction error: from each frame, the model (with its estimator's
  motion prediction, no further images) is driven along the future odometry
  until the needle is 1 cm deeper; its tip is compared with the tip measured
  when the needle gets there.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ParameterError
from ..estimation.factory import estimator_model, make_updater
from ..estimation.model_updater import ModelUpdater
from ..estimation.timeline import time_key
from ..io.archive import save_arrays
from ..model.codegen.build import ModelFunctions
from ..model.params import load_needle
from ..sim.camera_feed import CameraFeed
from ..sim.frames import Frame, FrameQueue
from ..sim.image_pipeline import ImagePipeline
from ..sim.phantom import Phantom, PhantomDraw
from ..sim.ultrasound_feed import UltrasoundFeed
from ..ultrasound.volume_file import write_volume
from ..vision.recording import RecordingWriter
from .blas import one_blas_thread
from .functions import load_experiment_functions
from .image_guidance import predicted_needle, tracker_guide
from .tracking_result import CASES, CaseRun, Recording, TrackingResult
from .tracking_settings import TrackingSettings

__all__ = ["record", "run_case", "run_tracking"]


def record(settings: TrackingSettings, plant_functions: ModelFunctions | None = None,
           estimator_functions: ModelFunctions | None = None, save_recording: str | Path | None = None,
           keep_frames_every: int = 0) -> tuple[Recording, PhantomDraw, ImagePipeline | None]:
    """Run the phantom along the insertion and film it.

    With ``tracker_kind = "images"`` every frame is rendered and tracked
    (:class:`~mpc_needle.sim.image_pipeline.ImagePipeline`).  The tracker
    searches where its own model predicts the needle: a case-5 model (UKF and
    cut-end correction at the frame rate) fed with the tracker's frames, whose
    uncertainty sets the search region.  A frame is processed while the next
    is exposed, so it reaches the estimators one camera period after capture.
    The five cases then run on the tracked frames, as with the point tracker.

    Parameters
    ----------
    settings : TrackingSettings
    plant_functions : ModelFunctions, optional
        Generated functions of the plant discretisation (loaded if omitted).
    estimator_functions : ModelFunctions, optional
        Generated functions of the estimator discretisation (the image tracker's model; loaded if omitted).
    save_recording : path, optional
        With images: write the run as a recording folder (:mod:`mpc_needle.vision.recording`: calibration,
        images, odometry poses); with ultrasound: the odometry poses and every volume as a tracked MetaImage
        file in ``volumes/`` (:mod:`mpc_needle.ultrasound.volume_file`).  The phantom's truth goes beside it in
        ``<folder>.truth.npz``, which a replay never reads.
    keep_frames_every : int
        With images, keep every n-th tracked stereo frame on the pipeline (for an animation; 0: none).

    Returns
    -------
    Recording
        Every frame's odometry, truth and measurement.
    PhantomDraw
        The phantom's drawn parameters.
    ImagePipeline or None
        The image pipeline (its statistics and the middle frame), if images were tracked.
    """
    s = settings
    K = s.frames
    fps = s.frame_rate_hz
    duration = K / fps
    plant = Phantom(replace(s.phantom, duration_s=duration), seed=s.seed, functions=plant_functions)
    p0, R = plant.initial_pose()
    d = R[:, 2]
    times = np.arange(K + 1) / fps
    positions = p0 + np.outer(times * s.insertion_speed_m_s, d)
    # the base positions as the robot's odometry reports them: what the estimators and a recording are given
    odometry = np.array([plant.odometry(p, R)[0] for p in positions])
    snaps = _snapshot_frames(s, K)
    true_off, true_tip, meas_tip = (np.zeros((K + 1, 3)) for _ in range(3))
    pts_all, arcs_all, cuts, needles = [], [], [], []
    covs_all: list = []
    arrivals = times.copy()
    L = plant.needle.length_m
    pipeline = guide = writer = None
    if save_recording is not None and s.tracker_kind not in ("images", "ultrasound"):
        raise ParameterError("save_recording", str(save_recording), 'a run with tracker_kind = "images" or '
                             '"ultrasound"', "track")
    if s.tracker_kind == "images":
        pipeline = ImagePipeline(s.imaging, s.seed, needle_length_m=L,
                                 needle_diameter_m=plant.true_needle.outer_diameter_m,
                                 surface_point_m=plant.model.surface_point, surface_normal=plant.model.surface_normal)
        guide = tracker_guide(s, estimator_functions)
        pipeline.keep_frame = K // 2
        pipeline.keep_every = int(keep_frames_every)
        if save_recording is not None:
            writer = RecordingWriter(save_recording, pipeline.calibration.file, needle=s.phantom.needle,
                                     tissue=s.phantom.tissue, frame_rate_hz=fps,
                                     notes=f"simulated: seed {s.seed}, motion {s.phantom.motion}")
    if s.tracker_kind == "ultrasound":
        middle = int(K / fps * s.ultrasound.scanner.probe.volume_rate_hz) // 2  # the volume kept for its figure
        every = 1 if keep_frames_every else 0  # an animation: every volume (2 Hz)
        pipeline = feed = UltrasoundFeed(replace(s.ultrasound, keep_volume=middle, keep_every=every), s.seed,
                                         period_s=1.0 / fps,
                                         needle_length_m=L,
                                         needle_diameter_m=plant.true_needle.outer_diameter_m, insertion_axis=d,
                                         surface_point_m=plant.model.surface_point,
                                         surface_normal=plant.model.surface_normal)
        guide = tracker_guide(s, estimator_functions)
        if save_recording is not None:
            writer = RecordingWriter(save_recording, None, needle=s.phantom.needle, tissue=s.phantom.tissue,
                                     frame_rate_hz=fps, notes=f"simulated ultrasound: seed {s.seed}, motion "
                                                              f"{s.phantom.motion}")
    else:
        feed = CameraFeed(pipeline or s.tracker, "tracking-camera", s.seed, s.faults, needle_length_m=L,
                          surface_point_m=plant.surface_point, surface_normal=plant.surface_normal,
                          processing_s=1.0 / fps if pipeline is not None else 0.0)
    try:
        _film(s, plant, feed, guide, writer, times, (positions, odometry), R, snaps, (true_off, true_tip, meas_tip),
              (pts_all, arcs_all, cuts, needles, covs_all), arrivals)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
        save_arrays(Path(str(save_recording) + ".truth.npz"), {"times_s": times, "true_tips_m": true_tip,
                                                                "true_offsets_m": true_off})
    rec = Recording(times, odometry, R, true_off, true_tip, carry_tips(meas_tip), tuple(pts_all), tuple(arcs_all),
                    np.array(sorted(snaps)), tuple(cuts), tuple(needles), arrivals,
                    tuple(covs_all) if any(c is not None for c in covs_all) else ())
    return rec, plant.draw, pipeline


def carry_tips(tips: np.ndarray) -> np.ndarray:
    """Measured tips (n, 3) with the frames that have none (NaN rows) filled: each keeps the last tracked tip,
    and those before the first tracked one take it (the image tracker's detection rate counts such frames).
    All NaN stays all NaN."""
    out = np.array(tips, float)
    good = np.flatnonzero(np.all(np.isfinite(out), axis=1))
    if len(good) == 0 or len(good) == len(out):
        return out
    last = np.maximum.accumulate(np.where(np.all(np.isfinite(out), axis=1), np.arange(len(out)), -1))
    return out[np.where(last >= 0, last, good[0])]


def _film(s: TrackingSettings, plant: Phantom, feed: CameraFeed, guide: ModelUpdater | None, writer, times, poses,
          R, snaps, truth, measured, arrivals) -> None:
    """The recording loop of :func:`record`: the phantom stepped (at the true ``positions``) and filmed every frame,
    the tracker's guide given the odometry, the arrays filled."""
    positions, odometry = poses
    true_off, true_tip, meas_tip = truth
    pts_all, arcs_all, cuts, needles, covs_all = measured
    L = plant.needle.length_m
    fps = s.frame_rate_hz
    for k in range(len(times)):
        plant.step(times[k], positions[k], R)
        if guide is not None:  # the tracker's own model: updated with the frames so far, it predicts this one
            guide.step(times[k], odometry[k], R, feed.arrivals(times[k]))
            prediction = predicted_needle(guide, times[k], prior=isinstance(feed, UltrasoundFeed))
            clean, sent = feed.capture(times[k], plant, True, prediction)
            if writer is not None and isinstance(feed, UltrasoundFeed):
                writer.add_pose(times[k], odometry[k], R)
                for vol in feed.completed:
                    write_volume(writer.path(f"volumes/{int(round(vol.capture_s * fps)):06d}.mha"), vol)
            elif writer is not None:
                writer.add(times[k], *feed.tracker.last_images, odometry[k], R)
        else:
            shot = feed.step(times[k], plant)
            clean, sent = shot.clean, shot.sent
        true_off[k], true_tip[k] = plant.offset, plant.model.state.tip
        meas_tip[k] = clean.points_m[0] if len(clean.points_m) else np.nan  # filled by carry_tips
        if isinstance(feed, UltrasoundFeed):  # a volume's frame belongs to its capture, the middle of its sweep
            pts_all.append(np.zeros((0, 3)))
            arcs_all.append(np.zeros(0))
            covs_all.append(np.zeros((0, 3, 3)))
            if sent is not None and sent.capture_s >= 0.0:
                kc = int(round(sent.capture_s * fps))
                pts_all[kc], arcs_all[kc], covs_all[kc] = sent.points_m, sent.arc_lengths_m, sent.covariances_m2
                arrivals[kc] = sent.arrival_s
        else:
            pts_all.append(sent.points_m)
            arcs_all.append(sent.arc_lengths_m)
            covs_all.append(None)
            arrivals[k] = sent.arrival_s
        if k in snaps:
            cuts.append(plant.model.cut_path_points()[1])
            needles.append(plant.model.points(np.linspace(0.0, L, 60)))


def _snapshot_frames(s: TrackingSettings, K: int) -> set[int]:
    """Frames of the snapshot instants, given for a 20 s insertion and scaled to the actual one."""
    scale = K / s.frame_rate_hz / 20.0
    return {min(K, int(round(t * scale * s.frame_rate_hz))) for t in s.snapshot_times_s}


def run_case(case: int, rate_hz: float, rec: Recording, settings: TrackingSettings,
             functions: ModelFunctions | None = None) -> CaseRun:
    """Run one update case at one imaging rate over a recording.

    Parameters
    ----------
    case : int
        1 to 5, see :data:`~mpc_needle.experiments.tracking_result.CASES`.
    rate_hz : float
        Imaging rate of the visual updates, Hz (one frame in frame_rate / rate).
    rec : Recording
    settings : TrackingSettings
    functions : ModelFunctions, optional
        Generated functions of the estimator discretisation.

    Returns
    -------
    CaseRun
    """
    if case not in CASES:
        raise ParameterError("case", case, "1..5")
    s = settings
    t_start = time.perf_counter()
    K = len(rec.times_s) - 1
    fps = s.frame_rate_hz
    every = int(round(fps / rate_hz))
    look = int(round(s.prediction_depth_m / s.insertion_speed_m_s * fps))
    needle = load_needle(s.phantom.needle)
    R = rec.base_rotation
    tips = np.zeros((K + 1, 3))
    offsets = np.zeros((K + 1, 3))
    pred_frames = np.arange(0, K - look + 1)
    pred_err = np.zeros(len(pred_frames))
    rejected_frames = np.zeros(K + 1, dtype=int)
    snaps = set(rec.snapshot_frames.tolist())
    if case == 1:
        tips = rec.base_positions_m + needle.length_m * R[:, 2]
        pred_err = np.linalg.norm(tips[pred_frames + look] - rec.measured_tips_m[pred_frames + look], axis=1)
        return _finish(case, rate_hz, rec, tips, offsets, pred_frames, pred_err,
                       tuple(np.zeros((0, 3)) for _ in snaps), rejected_frames, 0, t_start)
    model = estimator_model(needle, s.phantom.tissue, s.phantom.bevel_direction, s.model_stiffness_n_per_m2,
                            s.discretisation, functions)
    updater = make_updater(model, ukf=case in (4, 5), correct_cut_end=case in (3, 5), motion_model=s.motion_model,
                           rate_hz=rate_hz, measurement_std_m=s.tracker.noise_std_m,
                           process_variance_m2=s.variance_at(rate_hz), max_delay_s=s.max_delay_s)
    queue = FrameQueue()
    index = {}  # capture key -> frame index
    h_t = s.discretisation.cut_segment_length_m
    sub = max(1, int(math.ceil(s.prediction_depth_m / h_t - 1e-9)))
    cuts = []
    for k in range(K + 1):
        t = rec.times_s[k]
        image = k % every == 0
        if image and updater.active:
            queue.push(Frame(t, rec.arrivals_s[k], rec.points_m[k], rec.arc_lengths_m[k],
                             rec.covariances_m2[k] if rec.covariances_m2 else None))
            index[time_key(t)] = k
        update = updater.step(t, rec.base_positions_m[k], R, queue.step(t), capture=image)
        for frame, report in zip(update.frames, update.reports):
            if report is not None:
                rejected_frames[index[time_key(frame.capture_s)]] = report.rejected
        tips[k] = model.state.tip
        offsets[k] = model.tissue_offset
        if k in snaps:
            cuts.append(model.cut_path_points()[1])
        if k <= K - look:
            p0, p1 = rec.base_positions_m[k], rec.base_positions_m[k + look]
            ahead = [(t + j / sub * look / fps, p0 + j / sub * (p1 - p0), R) for j in range(1, sub + 1)]
            pred_err[k] = np.linalg.norm(updater.forecast(ahead).tip - rec.measured_tips_m[k + look])
    est = updater.estimator
    repairs = est.log.events if est is not None else 0
    stats = updater.timeline.stats().to_dict() if updater.timeline is not None else {}
    return _finish(case, rate_hz, rec, tips, offsets, pred_frames, pred_err, tuple(cuts), rejected_frames, repairs,
                   t_start, stats)


def _finish(case, rate_hz, rec, tips, offsets, pred_frames, pred_err, cuts, rejected_frames, repairs,
            t_start, timeline: dict | None = None) -> CaseRun:
    pos = np.linalg.norm(tips - rec.measured_tips_m, axis=1)
    pos_true = np.linalg.norm(tips - rec.true_tips_m, axis=1)
    for name, v in (("position error", pos), ("prediction error", pred_err)):
        if not np.all(np.isfinite(v)):
            raise FloatingPointError(f"case {case}: non-finite {name}")
    return CaseRun(case, float(rate_hz), tips, offsets, pos, pos_true, pred_frames, pred_err, cuts, rejected_frames,
                   int(rejected_frames.sum()), int(repairs), time.perf_counter() - t_start, timeline or {})


@one_blas_thread
def run_tracking(settings: TrackingSettings | None = None, cases=(1, 2, 3, 4, 5),
                 functions: tuple[ModelFunctions, ModelFunctions] | None = None,
                 save_recording: str | Path | None = None, keep_frames_every: int = 0) -> TrackingResult:
    """Record one seeded insertion into the moving phantom and run the update cases at each rate.

    Cases 1 and 2 do not use images, so they run once and are reported for every rate.

    Parameters
    ----------
    settings : TrackingSettings, optional
    cases : iterable of int
        Which of the cases 1-5 to run.
    functions : (ModelFunctions, ModelFunctions), optional
        From :func:`~mpc_needle.experiments.functions.load_experiment_functions` (loaded if omitted).
    save_recording : path, optional
        Write the run as a recording folder (``tracker_kind = "images"`` or ``"ultrasound"``), see :func:`record`.
    keep_frames_every : int
        With images, keep every n-th tracked stereo frame in ``stereo_frames`` (for an animation; 0: none); with
        ultrasound, any n keeps every volume there (UltrasoundFrame).

    Returns
    -------
    TrackingResult

    Examples
    --------
    Paper cases 1 (rigid needle) and 4 (flexible needle and UKF) on a 3 cm insertion into the moving phantom:
    the UKF brings the tip position error at 30 Hz to a fraction of the rigid model's.

    >>> import mpc_needle as mn
    >>> res = mn.run_tracking(mn.TrackingSettings(seed=0, insertion_depth_m=0.03), cases=(1, 4))
    >>> sorted(res.runs)                                  # (case, imaging rate in Hz)
    [(1, 1.0), (1, 30.0), (4, 1.0), (4, 30.0)]
    >>> rigid, ukf = (res.summary()["cases"][c]["30"]["position_error_mm"][0] for c in ("1", "4"))  # means
    >>> bool(ukf < rigid / 2)
    True
    """
    s = settings or TrackingSettings()
    t0 = time.perf_counter()
    est_funs, plant_funs = functions or load_experiment_functions(s)
    rec, draw, pipeline = record(s, plant_funs, est_funs, save_recording, keep_frames_every)
    runs = {}
    for case in cases:
        if case in (1, 2):
            base = run_case(case, s.rates_hz[0], rec, s, est_funs)
            for r in s.rates_hz:
                runs[(case, r)] = replace(base, rate_hz=float(r))
        else:
            for r in s.rates_hz:
                runs[(case, r)] = run_case(case, r, rec, s, est_funs)
    if pipeline is None:
        return TrackingResult(s, draw, rec, runs, time.perf_counter() - t0)
    if isinstance(pipeline, UltrasoundFeed):
        return TrackingResult(s, draw, rec, runs, time.perf_counter() - t0, pipeline.summary(),
                              ultrasound_frame=pipeline.kept, stereo_frames=tuple(pipeline.kept_frames))
    return TrackingResult(s, draw, rec, runs, time.perf_counter() - t0, pipeline.summary(), pipeline.kept,
                          tuple(pipeline.kept_frames))
