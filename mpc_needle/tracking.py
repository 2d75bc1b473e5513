"""The tracking experiment of the paper's Section III-B, on the simulated phantom.

A ``chiba-22g`` needle is inserted along its shaft at 5 mm/s over 10 cm into
a moving :class:`~mpc_needle.phantom.Phantom`.  Two orthogonal cameras track
points along the needle at 30 frames/s.  Five model-update cases run on the
same recorded frames:

1. straight rigid needle at the odometry pose;
2. flexible model, cut path extended from the model tip, no visual update;
3. as 2, with the cut-path end moved to the measured tip (:meth:`NeedleModel.correct_cut_end`);
4. as 2, with the UKF tissue-motion update (:class:`TissueMotionEstimator`);
5. as 3, with the UKF.

At an imaging rate below the frame rate (1 Hz: one frame in 30) the visual
updates use only those frames; the model still runs every frame, predicting.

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
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .cameras import StereoTracker
from .codegen import ModelFunctions, load_functions
from .errors import ParameterError, check_seed
from .estimator import MOTION_MODELS, EstimatorSettings, TissueMotionEstimator
from .faults import FaultInjector, TrackingFaults
from .layout import ShapeLayout
from .measurement_timeline import MeasurementTimeline
from .model import NeedleModel
from .params import Discretisation, NeedleParams, TissueParams, load_needle, load_tissue
from .phantom import Phantom, PhantomDraw, PhantomSettings

CASES = {
    1: "rigid needle",
    2: "flexible, cut path from model tip",
    3: "flexible, cut-path end from measured tip",
    4: "flexible + UKF tissue motion",
    5: "measured cut-path end + UKF",
}
#: Paper Table II (mean, std in mm): {case: {rate: (position, prediction)}}.
PAPER_TABLE_II = {
    1: {30: ((5.9, 3.9), (6.0, 3.5)), 1: ((5.9, 3.9), (6.0, 3.5))},
    2: {30: ((6.1, 3.0), (6.2, 2.5)), 1: ((6.1, 3.0), (6.2, 2.5))},
    3: {30: ((2.1, 1.6), (2.5, 1.7)), 1: ((1.9, 1.5), (2.4, 1.7))},
    4: {30: ((0.6, 0.3), (2.0, 1.4)), 1: ((0.9, 0.5), (2.5, 1.8))},
    5: {30: ((0.4, 0.2), (1.9, 1.4)), 1: ((0.7, 0.5), (2.3, 1.7))},
}
#: Case 3 has no filter: a measured tip farther than this from the model tip (m) is
#: taken for a false detection and does not move the cut-path end.  1 cm is above the
#: largest clean case-3 tip error (8.1 mm, manual motion, seeds 0-9), so clean runs are
#: unchanged; an outlier landing within 1 cm of the model tip is still accepted.
TIP_GATE_M = 0.01
#: Paper's process noise σ_w² (m²) per filter step at 30 Hz and at 1 Hz.
PAPER_PROCESS_VARIANCE = {30.0: 1e-8, 1.0: 3e-6}


def process_variance_for(rate_hz: float) -> float:
    """σ_w² (m²) per filter step at an imaging rate: the paper's values at 30 and 1 Hz, log-interpolated between."""
    lo, hi = math.log(1.0), math.log(30.0)
    a = (math.log(rate_hz) - lo) / (hi - lo)
    v1, v30 = math.log(PAPER_PROCESS_VARIANCE[1.0]), math.log(PAPER_PROCESS_VARIANCE[30.0])
    return float(math.exp(v1 + a * (v30 - v1)))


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
    snapshot_times_s: tuple[float, ...] = (0.5, 6.0, 13.0, 18.0)
    faults: TrackingFaults = field(default_factory=TrackingFaults)
    max_delay_s: float = 0.5

    def __post_init__(self) -> None:
        src = "track"
        check_seed(self.seed, src)
        if not (isinstance(self.max_delay_s, (int, float)) and math.isfinite(self.max_delay_s)
                and 0 <= self.max_delay_s <= 10):
            raise ParameterError("max_delay_s", self.max_delay_s, "0 <= delay <= 10 s", src)
        for t in self.snapshot_times_s:
            if not (math.isfinite(t) and 0.0 <= t <= 20.0):
                raise ParameterError("snapshot_times_s", t, "0 <= t <= 20 s (instants of a 20 s insertion)", src)
        for pair in self.process_variance_m2:
            if len(pair) != 2 or not (math.isfinite(pair[1]) and pair[1] > 0):
                raise ParameterError("process_variance_m2", pair, "(rate_hz, variance_m2 > 0) pairs", src)
        if not (math.isfinite(self.frame_rate_hz) and 1.0 <= self.frame_rate_hz <= 1000.0):
            raise ParameterError("frame_rate_hz", self.frame_rate_hz, "1 <= rate <= 1000 Hz", src)
        if not self.rates_hz:
            raise ParameterError("rates", self.rates_hz, "at least one imaging rate", src)
        for r in self.rates_hz:
            ratio = self.frame_rate_hz / r if r > 0 else math.inf
            if not (math.isfinite(ratio) and abs(ratio - round(ratio)) < 1e-9 and ratio >= 1):
                raise ParameterError("rates", r, f"a rate that divides the frame rate {self.frame_rate_hz:g} Hz", src)
        if not (math.isfinite(self.insertion_speed_m_s) and 1e-4 <= self.insertion_speed_m_s <= 0.05):
            raise ParameterError("insertion_speed_m_s", self.insertion_speed_m_s, "1e-4 <= v <= 0.05 m/s", src)
        length = load_needle(self.phantom.needle).length_m
        if not (math.isfinite(self.insertion_depth_m) and 0.005 <= self.insertion_depth_m <= 0.95 * length):
            raise ParameterError("insertion_depth_m", self.insertion_depth_m,
                                 f"0.005 <= depth <= {0.95 * length:.3g} m (95 % of the needle)", src)
        if not (math.isfinite(self.prediction_depth_m) and 0 < self.prediction_depth_m < self.insertion_depth_m):
            raise ParameterError("prediction_depth_m", self.prediction_depth_m, "0 < look-ahead < insertion depth", src)
        if self.motion_model not in MOTION_MODELS:
            raise ParameterError("motion_model", self.motion_model, " | ".join(MOTION_MODELS), src)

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


@dataclass(frozen=True)
class Recording:
    """What the plant and the cameras produced, frame by frame.

    Attributes
    ----------
    times_s : ndarray, shape (K+1,)
        Frame times, s.
    base_positions_m : ndarray, shape (K+1, 3)
        Base position from odometry, m.
    base_rotation : ndarray, shape (3, 3)
        Constant base rotation (insertion along the shaft).
    true_offsets_m, true_tips_m, measured_tips_m : ndarray, shape (K+1, 3)
        Phantom translation, true tip and (clean) measured tip per frame, m.
    points_m : tuple of ndarray
        Points per frame as the estimator receives them, (k_i, 3), tip first
        (with the settings' faults injected, if any).
    arc_lengths_m : tuple of ndarray
        Their arc lengths from the base, m.
    snapshot_frames : ndarray of int
        Frames of the snapshot instants (sorted).
    true_cut_paths_m : tuple of ndarray
        The plant's rest cut path (world) at each snapshot time.
    true_needles_m : tuple of ndarray
        The plant needle's points (world) at each snapshot time.
    arrival_times_s : ndarray, shape (K+1,)
        When each frame reaches the estimator, s (its capture time without latency).
    """

    times_s: np.ndarray
    base_positions_m: np.ndarray
    base_rotation: np.ndarray
    true_offsets_m: np.ndarray
    true_tips_m: np.ndarray
    measured_tips_m: np.ndarray
    points_m: tuple
    arc_lengths_m: tuple
    snapshot_frames: np.ndarray
    true_cut_paths_m: tuple
    true_needles_m: tuple
    arrival_times_s: np.ndarray | None = None

    @property
    def arrivals_s(self) -> np.ndarray:
        """Arrival time of each frame, s."""
        return self.times_s if self.arrival_times_s is None else self.arrival_times_s


@dataclass(frozen=True)
class CaseRun:
    """One update case at one imaging rate.

    Attributes
    ----------
    case : int
    rate_hz : float
    tips_m : ndarray, shape (K+1, 3)
        Model tip after each frame's update.
    offsets_m : ndarray, shape (K+1, 3)
        The model's tissue translation (the UKF estimate; zero without UKF).
    position_error_m : ndarray, shape (K+1,)
        |model tip - measured tip| per frame.
    position_error_true_m : ndarray, shape (K+1,)
        |model tip - true tip| per frame.
    prediction_frames : ndarray of int
        Frames from which a 1 cm prediction was made.
    prediction_error_m : ndarray
        |predicted tip - tip measured 1 cm later|, per prediction frame.
    cut_paths_m : tuple of ndarray
        Model rest cut path (world) at each snapshot frame.
    rejected_per_frame : ndarray of int, shape (K+1,)
        Points the estimator dropped (non-finite) or gated at each frame.
    rejected_points, covariance_repairs : int
        Estimator log totals (0 without UKF); repairs include gate bypasses
        and regularisations of the innovation covariance.
    seconds : float
        Wall time of this run, s.
    timeline : dict
        :class:`~mpc_needle.measurement_timeline.TimelineStats` of the UKF
        cases (frames received, rewinds for out-of-order arrival, late drops).
    """

    case: int
    rate_hz: float
    tips_m: np.ndarray
    offsets_m: np.ndarray
    position_error_m: np.ndarray
    position_error_true_m: np.ndarray
    prediction_frames: np.ndarray
    prediction_error_m: np.ndarray
    cut_paths_m: tuple
    rejected_per_frame: np.ndarray
    rejected_points: int
    covariance_repairs: int
    seconds: float
    timeline: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TrackingResult:
    """The recording and every case run of one seeded experiment."""

    settings: TrackingSettings
    phantom: PhantomDraw
    recording: Recording
    runs: dict  # (case, rate_hz) -> CaseRun
    seconds: float

    def summary(self) -> dict:
        """The ``--json`` object (Table II of this run, the phantom draw)."""
        return summarise([self])


def _stats_mm(values: np.ndarray) -> list[float] | None:
    v = np.asarray(values, float)
    if v.size == 0:
        return None
    return [round(float(np.mean(v)) * 1e3, 4), round(float(np.std(v)) * 1e3, 4)]


def rate_key(rate_hz: float) -> str:
    """"30", "1", "0.5": the JSON key of an imaging rate."""
    return f"{rate_hz:g}"


def summarise(results: list[TrackingResult]) -> dict:
    """Table II pooled over the frames of several runs (seeds): mean ± std in mm.

    Parameters
    ----------
    results : list of TrackingResult
        Runs with the same cases and rates (typically one per seed).

    Returns
    -------
    dict
        ``{"cases": {"1": {"30": {"position_error_mm": [m, s], "prediction_error_mm": [m, s],
        "position_error_true_mm": [m, s], "rejected_points": n, "covariance_repairs": n}, ...}, ...},
        "phantom": {...}, "seeds": [...], ...}``.  ``phantom`` holds the drawn parameters of a
        single run, or ``{"per_seed": [...]}`` for several.
    """
    first = results[0]
    cases: dict = {}
    for (case, rate), _ in sorted(first.runs.items()):
        runs = [r.runs[(case, rate)] for r in results]
        cases.setdefault(str(case), {})[rate_key(rate)] = {
            "position_error_mm": _stats_mm(np.concatenate([c.position_error_m for c in runs])),
            "prediction_error_mm": _stats_mm(np.concatenate([c.prediction_error_m for c in runs])),
            "position_error_true_mm": _stats_mm(np.concatenate([c.position_error_true_m for c in runs])),
            "rejected_points": int(sum(c.rejected_points for c in runs)),
            "covariance_repairs": int(sum(c.covariance_repairs for c in runs)),
        }
        if runs[0].timeline:
            cases[str(case)][rate_key(rate)]["timeline"] = {
                k: (max if k == "max_delay_s" else sum)(c.timeline[k] for c in runs) for k in runs[0].timeline}
    phantom = first.phantom.to_dict() if len(results) == 1 else {"per_seed": [r.phantom.to_dict() for r in results]}
    return {"cases": cases, "phantom": phantom, "seeds": [r.settings.seed for r in results],
            "motion": first.settings.phantom.motion, "motion_model": first.settings.motion_model,
            "seconds": round(sum(r.seconds for r in results), 3)}


# --------------------------------------------------------------------------- runs
def record(settings: TrackingSettings, plant_functions: ModelFunctions | None = None) -> tuple[Recording, PhantomDraw]:
    """Run the phantom along the insertion and film it.

    Parameters
    ----------
    settings : TrackingSettings
    plant_functions : ModelFunctions, optional
        Generated functions of the plant discretisation (loaded if omitted).

    Returns
    -------
    Recording
        Every frame's odometry, truth and measurement.
    PhantomDraw
        The phantom's drawn parameters.
    """
    s = settings
    K = s.frames
    fps = s.frame_rate_hz
    duration = K / fps
    plant = Phantom(replace(s.phantom, duration_s=duration), seed=s.seed, functions=plant_functions)
    rng = np.random.default_rng([int(s.seed), 0xCA3])
    p0, R = plant.initial_pose()
    d = R[:, 2]
    times = np.arange(K + 1) / fps
    positions = p0 + np.outer(times * s.insertion_speed_m_s, d)
    snaps = _snapshot_frames(s, K)
    true_off, true_tip, meas_tip = (np.zeros((K + 1, 3)) for _ in range(3))
    pts_all, arcs_all, cuts, needles = [], [], [], []
    arrivals = times.copy()
    L = plant.needle.length_m
    injector = FaultInjector(s.faults, s.seed, L, plant.model.surface_point, plant.model.surface_normal) \
        if s.faults.active else None
    for k in range(K + 1):
        plant.move(times[k], positions[k], R)
        st = plant.model.state
        arcs = s.tracker.arc_lengths(L, st.free_length_m)
        pts = s.tracker.observe(plant.model.points(arcs), rng)
        true_off[k], true_tip[k], meas_tip[k] = plant.offset, st.tip, pts[0]
        if injector is not None:
            frame = injector.apply(times[k], pts, arcs)
            pts, arcs, arrivals[k] = frame.points_m, frame.arc_lengths_m, frame.arrival_s
        pts_all.append(pts)
        arcs_all.append(arcs)
        if k in snaps:
            cuts.append(plant.model.cut_path_points()[1])
            needles.append(plant.model.points(np.linspace(0.0, L, 60)))
    rec = Recording(times, positions, R, true_off, true_tip, meas_tip, tuple(pts_all), tuple(arcs_all),
                    np.array(sorted(snaps)), tuple(cuts), tuple(needles), arrivals)
    return rec, plant.draw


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
        1 to 5, see :data:`CASES`.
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
    L = needle.length_m
    tips = np.zeros((K + 1, 3))
    offsets = np.zeros((K + 1, 3))
    pred_frames = np.arange(0, K - look + 1)
    pred_err = np.zeros(len(pred_frames))
    rejected_frames = np.zeros(K + 1, dtype=int)
    snaps = list(rec.snapshot_frames)
    cuts = []
    if case == 1:
        d = R[:, 2]
        tips = rec.base_positions_m + L * d
        pred_err = np.linalg.norm(tips[pred_frames + look] - rec.measured_tips_m[pred_frames + look], axis=1)
        return _finish(case, rate_hz, rec, tips, offsets, pred_frames, pred_err, tuple(np.zeros((0, 3)) for _ in snaps),
                       rejected_frames, 0, t_start)
    model = estimator_model(needle, s.phantom, s.model_stiffness_n_per_m2, s.discretisation, functions)
    uses_ukf, corrects = case in (4, 5), case in (3, 5)
    est = None
    if uses_ukf:
        est = experiment_estimator(model, s.motion_model, s.variance_at(rate_hz), s.tracker, rate_hz)
    dynamic = uses_ukf and est.settings.predicts_motion
    timeline = MeasurementTimeline(est, s.max_delay_s, first_dt_s=1.0 / rate_hz) if uses_ukf else None
    h_t = s.discretisation.cut_segment_length_m
    sub = max(1, int(math.ceil(s.prediction_depth_m / h_t - 1e-9)))
    arrivals = rec.arrivals_s
    deliveries = sorted(range(0, K + 1, every), key=lambda j: (arrivals[j], j))  # arrival order
    nxt, last_corrected = 0, -1
    for k in range(K + 1):
        t = rec.times_s[k]
        t_img = timeline.time_s if timeline is not None else None
        if dynamic and t_img is not None:
            model.tissue_offset = timeline.offset_at(t)
        model.update(rec.base_positions_m[k], R)
        if case >= 3:
            if timeline is not None and k % every == 0:
                timeline.record_model(t)
            delivered = False
            while nxt < len(deliveries) and arrivals[deliveries[nxt]] <= t + 1e-9:
                j = deliveries[nxt]
                nxt += 1
                delivered = True
                pts, arcs = rec.points_m[j], rec.arc_lengths_m[j]
                if timeline is not None:
                    rep = timeline.receive(rec.times_s[j], pts, arcs, arrival_s=t)
                    if rep is not None:
                        rejected_frames[j] = rep.rejected
                tip_seen = len(arcs) > 0 and abs(arcs[0] - L) < 1e-9 and np.all(np.isfinite(pts[0]))
                if corrects and tip_seen and j > last_corrected:
                    # a late tip is carried forward by the model tip's motion since its capture
                    tip = pts[0] + (model.state.tip - tips[j]) if j < k else pts[0]
                    if np.linalg.norm(tip - model.state.tip) < TIP_GATE_M:
                        model.correct_cut_end(tip)
                        last_corrected = j
            if delivered:
                if timeline is not None:
                    model.tissue_offset = timeline.offset_at(t)
                model.refresh()
        t_img = timeline.time_s if timeline is not None else None
        tips[k] = model.state.tip
        offsets[k] = model.tissue_offset
        if k in snaps:
            cuts.append(model.cut_path_points()[1])
        if k <= K - look:
            snap = model.snapshot()
            for j in range(1, sub + 1):
                frac = j / sub
                tj = t + frac * look / fps
                if dynamic and t_img is not None:
                    model.tissue_offset = est.offset_after(tj - t_img)
                model.update(rec.base_positions_m[k] + frac * (rec.base_positions_m[k + look] - rec.base_positions_m[k]),
                             R)
            pred_err[k] = np.linalg.norm(model.state.tip - rec.measured_tips_m[k + look])
            model.restore(snap)
    repairs = est.log.events if est else 0
    stats = timeline.stats().to_dict() if timeline is not None else {}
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


def estimator_model(needle: NeedleParams, phantom: PhantomSettings, stiffness_n_per_m2: float,
                    discretisation: Discretisation, functions: ModelFunctions | None = None) -> NeedleModel:
    """The estimator's model of an experiment: the phantom's needle and bevel direction, the phantom's
    tissue file with K_T = ``stiffness_n_per_m2`` (N/m², see :func:`estimator_tissue`), its own resolution."""
    return NeedleModel(needle, estimator_tissue(phantom.tissue, stiffness_n_per_m2), discretisation,
                       bevel_direction=phantom.bevel_direction, functions=functions)


def experiment_estimator(model: NeedleModel, motion_model: str, process_variance_m2: float,
                         tracker: StereoTracker, rate_hz: float) -> TissueMotionEstimator:
    """The UKF of an experiment: σ_w² (m²) per step at the imaging rate ``rate_hz`` (Hz), σ_n from the tracker."""
    settings = EstimatorSettings(motion_model=motion_model, process_variance_m2=process_variance_m2,
                                 measurement_std_m=tracker.noise_std_m)
    return TissueMotionEstimator(model, settings, dt=1.0 / rate_hz)


def estimator_tissue(name: str, stiffness_n_per_m2: float) -> TissueParams:
    """The estimator model's tissue: a single-layer file gets ``stiffness_n_per_m2`` (paper: 3202);
    a layered one keeps its nominal layers."""
    tissue = load_tissue(name)
    return tissue.with_stiffness(stiffness_n_per_m2) if len(tissue.layers) == 1 else tissue


def load_experiment_functions(settings: TrackingSettings) -> tuple[ModelFunctions, ModelFunctions]:
    """Generated functions of the estimator model and of the plant (built once, cached).

    Returns
    -------
    (ModelFunctions, ModelFunctions)
        Estimator functions, plant functions.
    """
    needle = load_needle(settings.phantom.needle)
    out = []
    for d in (settings.discretisation, settings.phantom.discretisation):
        lay = ShapeLayout.for_needle(d.segment_count(needle.length_m), d.order, needle.length_m,
                                     d.cut_segment_length_m)
        out.append(load_functions(lay))
    return out[0], out[1]


def run_tracking(settings: TrackingSettings | None = None, cases=(1, 2, 3, 4, 5),
                 functions: tuple[ModelFunctions, ModelFunctions] | None = None) -> TrackingResult:
    """Record one seeded insertion into the moving phantom and run the update cases at each rate.

    Cases 1 and 2 do not use images, so they run once and are reported for every rate.

    Parameters
    ----------
    settings : TrackingSettings, optional
    cases : iterable of int
        Which of the cases 1-5 to run.
    functions : (ModelFunctions, ModelFunctions), optional
        From :func:`load_experiment_functions` (loaded if omitted).

    Returns
    -------
    TrackingResult
    """
    s = settings or TrackingSettings()
    t0 = time.perf_counter()
    est_funs, plant_funs = functions or load_experiment_functions(s)
    rec, draw = record(s, plant_funs)
    runs = {}
    for case in cases:
        if case in (1, 2):
            base = run_case(case, s.rates_hz[0], rec, s, est_funs)
            for r in s.rates_hz:
                runs[(case, r)] = CaseRun(**{**base.__dict__, "rate_hz": float(r)})
        else:
            for r in s.rates_hz:
                runs[(case, r)] = run_case(case, r, rec, s, est_funs)
    return TrackingResult(s, draw, rec, runs, time.perf_counter() - t0)
