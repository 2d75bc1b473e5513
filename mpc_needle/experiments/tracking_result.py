"""The result of the tracking experiment: its recording, its case runs, Table II, its files.

Files (:func:`save_tracking`, read back by :func:`load_tracking`): ``track.json``
(pooled summary, settings, each seed's phantom draw and case counters,
provenance), one ``track-seed<S>.npz`` of arrays per seed, and the figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import ParameterError
from ..io.archive import from_dict, load_arrays, read_json, save_arrays, save_figure, write_json
from ..io.provenance import provenance
from ..sim.phantom import PhantomDraw
from .tracking_settings import TrackingSettings

__all__ = ["CASES", "PAPER_TABLE_II", "Recording", "CaseRun", "TrackingResult", "summarise", "rate_key",
           "save_tracking", "load_tracking", "format_table", "format_fault_counts"]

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
    covariances_m2 : tuple of ndarray
        The tracker's covariance of each point, (k_i, 3, 3) per frame, m² (an ultrasound detector's); empty: the
        estimator's isotropic measurement noise.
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
    covariances_m2: tuple = ()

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
        ‖model tip - measured tip‖ per frame.
    position_error_true_m : ndarray, shape (K+1,)
        ‖model tip - true tip‖ per frame.
    prediction_frames : ndarray of int
        Frames from which a 1 cm prediction was made.
    prediction_error_m : ndarray
        ‖predicted tip - tip measured 1 cm later‖, per prediction frame.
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
        :class:`~mpc_needle.estimation.timeline.TimelineStats` of the UKF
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
    """The recording and every case run of one seeded experiment.

    Attributes
    ----------
    settings : TrackingSettings
    phantom : PhantomDraw or None
        The drawn phantom (None for a replayed recording).
    recording : Recording
    runs : dict
        ``(case, rate_hz) -> CaseRun``.
    seconds : float
        Wall time, s.
    tracker : dict
        The image tracker's statistics against the plant's truth (``tracker_kind = "images"``), else {}.
    stereo_frame : StereoFrame or None
        One frame of the image tracker (the middle one), kept for its figure; not saved with the arrays.
    stereo_frames : tuple of StereoFrame (or of UltrasoundFrame)
        Frames kept for an animation (``run_tracking(keep_frames_every=n)``; under ultrasound, every volume);
        not saved with the arrays.
    ultrasound_frame : UltrasoundFrame or None
        The middle volume of an ultrasound run with its detection, kept for its figure; not saved with the arrays.

    Examples
    --------
    Made by :func:`~mpc_needle.experiments.tracking.run_tracking`; ``save`` writes it and ``load`` reads it
    back, with the same Table II figures:

    >>> import tempfile
    >>> import mpc_needle as mn
    >>> res = mn.run_tracking(mn.TrackingSettings(seed=0, insertion_depth_m=0.03), cases=(4,))
    >>> with tempfile.TemporaryDirectory() as out:
    ...     arrays, sidecar = res.save(out, figures=False)   # track-seed0.npz and track.json
    ...     again = mn.TrackingResult.load(arrays)
    >>> again.summary()["cases"] == res.summary()["cases"]
    True
    >>> fig = res.plot(kind="fig3")                          # paper Fig. 3, a matplotlib Figure
    """

    settings: TrackingSettings
    phantom: PhantomDraw
    recording: Recording
    runs: dict
    seconds: float
    tracker: dict = field(default_factory=dict)
    stereo_frame: object | None = None
    stereo_frames: tuple = ()
    ultrasound_frame: object | None = None

    def summary(self) -> dict:
        """The ``--json`` object (Table II of this run, the phantom draw); see :func:`summarise`."""
        return summarise([self])

    def plot(self, ax=None, kind: str = "fig3", rate_hz: float | None = None):
        """Paper Fig. 3 (``"fig3"``: motion, estimate and errors) or Fig. 4 (``"fig4"``: cut paths at
        ``rate_hz``, default the first rate).  ``ax``: the axes to draw on, or None.  Returns the figure."""
        from ..plotting import tracking as plots

        if kind == "fig3":
            return plots.plot_tracking_errors(self, ax=ax)
        if kind == "fig4":
            return plots.plot_cut_paths(self, rate_hz, ax=ax)
        raise ValueError(f"kind must be fig3 or fig4, not {kind!r}")

    def save(self, out_dir: str | Path, figures: bool = True) -> list[Path]:
        """Write this run as :func:`save_tracking` does for one seed; returns the paths."""
        return save_tracking([self], out_dir, figures)

    @classmethod
    def load(cls, path: str | Path) -> "TrackingResult":
        """Read one seed's run: a ``track-seed<S>.npz`` written by :func:`save_tracking`, or a directory
        holding exactly one."""
        p = Path(path)
        if p.is_dir():
            files = sorted(p.glob("track-seed*.npz"))
            if len(files) != 1:
                raise ParameterError("path", str(p), "a track-seed<S>.npz file, or a directory with exactly one")
            p = files[0]
        return _load_seed(p, read_json(p.parent / "track.json"))


def _stats_mm(values: np.ndarray) -> list[float] | None:
    """[mean, std] in mm, or None if there are no values or they are unknown (a replay has no truth)."""
    v = np.asarray(values, float)
    if v.size == 0 or not np.all(np.isfinite(v)):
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
    draws = [r.phantom.to_dict() if r.phantom is not None else {} for r in results]  # a replay has no phantom
    phantom = draws[0] if len(results) == 1 else {"per_seed": draws}
    out = {"cases": cases, "phantom": phantom, "seeds": [r.settings.seed for r in results],
           "motion": first.settings.phantom.motion, "motion_model": first.settings.motion_model,
           "seconds": round(sum(r.seconds for r in results), 3)}
    if first.tracker:
        key = "ultrasound" if first.tracker["kind"] == "ultrasound" else "tracker"
        out[key] = first.tracker if len(results) == 1 else {"kind": first.tracker["kind"],
                                                             "per_seed": [r.tracker for r in results]}
    return out



def series(result: TrackingResult) -> dict[str, np.ndarray]:
    """All time series of one run as flat arrays (the ``.npz`` content)."""
    rec = result.recording
    counts = [len(a) for a in rec.arc_lengths_m]
    out = {
        "times_s": rec.times_s, "base_positions_m": rec.base_positions_m, "base_rotation": rec.base_rotation,
        "true_offsets_m": rec.true_offsets_m, "true_tips_m": rec.true_tips_m, "measured_tips_m": rec.measured_tips_m,
        "points_m": np.concatenate(rec.points_m), "points_arc_length_m": np.concatenate(rec.arc_lengths_m),
        "points_frame": np.repeat(np.arange(len(counts)), counts), "snapshot_frames": rec.snapshot_frames,
    }
    for (case, rate), run in sorted(result.runs.items()):
        key = f"case{case}_{rate_key(rate)}hz"
        out[f"{key}_tips_m"] = run.tips_m
        out[f"{key}_offsets_m"] = run.offsets_m
        out[f"{key}_position_error_m"] = run.position_error_m
        out[f"{key}_position_error_true_m"] = run.position_error_true_m
        out[f"{key}_prediction_frames"] = run.prediction_frames
        out[f"{key}_prediction_error_m"] = run.prediction_error_m
        out[f"{key}_rejected_points"] = run.rejected_per_frame
        out[f"{key}_cut_paths_m"] = np.concatenate(run.cut_paths_m) if run.cut_paths_m else np.zeros((0, 3))
        out[f"{key}_cut_path_counts"] = np.array([len(c) for c in run.cut_paths_m], dtype=int)
    out["true_cut_paths_m"] = np.concatenate(rec.true_cut_paths_m) if rec.true_cut_paths_m else np.zeros((0, 3))
    out["true_cut_path_counts"] = np.array([len(c) for c in rec.true_cut_paths_m], dtype=int)
    out["true_needles_m"] = np.array(rec.true_needles_m).reshape(-1, 3)
    out["true_needle_counts"] = np.array([len(c) for c in rec.true_needles_m], dtype=int)
    out["arrival_times_s"] = rec.arrivals_s
    return out


def _case_counters(c: CaseRun) -> dict:
    return {"case": c.case, "rate_hz": c.rate_hz, "rejected_points": c.rejected_points,
            "covariance_repairs": c.covariance_repairs, "seconds": c.seconds, "timeline": c.timeline}


def save_tracking(results: list[TrackingResult], out_dir: str | Path, figures: bool = True) -> list[Path]:
    """Write ``track.json`` (pooled summary, settings, per-seed draws and counters, provenance), one
    ``track-seed<S>.npz`` per run and, for the first run, ``fig3_errors.png`` and
    ``fig4_cut_paths_<rate>hz.png``.

    Returns the written paths.
    """
    out = Path(out_dir)
    written = [save_arrays(out / f"track-seed{r.settings.seed}.npz", series(r)) for r in results]
    runs = {str(r.settings.seed): {"phantom": r.phantom.to_dict(), "seconds": r.seconds,
                                   "cases": [_case_counters(c) for _, c in sorted(r.runs.items())]}
            for r in results}
    doc = {"summary": summarise(results), "settings": results[0].settings.to_dict(), "provenance": provenance(),
           "seeds": [r.settings.seed for r in results], "runs": runs}
    written.append(write_json(out / "track.json", doc))
    if figures:
        first = results[0]
        written.append(save_figure(first.plot(kind="fig3"), out / "fig3_errors.png"))
        if first.stereo_frame is not None:
            from ..plotting.images import plot_stereo_frame

            written.append(save_figure(plot_stereo_frame(first.stereo_frame), out / "stereo_frame.png"))
        if first.ultrasound_frame is not None:
            from ..plotting.ultrasound import plot_volume

            written.append(save_figure(plot_volume(first.ultrasound_frame), out / "ultrasound_volume.png"))
        written += [save_figure(first.plot(kind="fig4", rate_hz=rate), out / f"fig4_cut_paths_{rate_key(rate)}hz.png")
                    for rate in first.settings.rates_hz]
    return written


def _split(flat: np.ndarray, counts: np.ndarray) -> tuple:
    bounds = np.r_[0, np.cumsum(counts)]
    return tuple(flat[a:b] for a, b in zip(bounds[:-1], bounds[1:]))


def _load_seed(path: Path, doc: dict) -> TrackingResult:
    a = load_arrays(path)
    settings = from_dict(TrackingSettings, doc["settings"])
    seed = int(path.stem.removeprefix("track-seed"))
    settings = replace(settings, seed=seed)
    meta = doc.get("runs", {}).get(str(seed))
    if meta is None:
        raise ParameterError("track.json", str(path.parent / "track.json"), f"the run of seed {seed}")
    counts = np.bincount(a["points_frame"], minlength=len(a["times_s"]))
    rec = Recording(a["times_s"], a["base_positions_m"], a["base_rotation"], a["true_offsets_m"], a["true_tips_m"],
                    a["measured_tips_m"], _split(a["points_m"], counts), _split(a["points_arc_length_m"], counts),
                    a["snapshot_frames"], _split(a["true_cut_paths_m"], a["true_cut_path_counts"]),
                    _split(a["true_needles_m"], a["true_needle_counts"]), a["arrival_times_s"])
    runs = {}
    for c in meta["cases"]:
        case, rate = int(c["case"]), float(c["rate_hz"])
        key = f"case{case}_{rate_key(rate)}hz"
        runs[(case, rate)] = CaseRun(case, rate, a[f"{key}_tips_m"], a[f"{key}_offsets_m"],
                                     a[f"{key}_position_error_m"], a[f"{key}_position_error_true_m"],
                                     a[f"{key}_prediction_frames"], a[f"{key}_prediction_error_m"],
                                     _split(a[f"{key}_cut_paths_m"], a[f"{key}_cut_path_counts"]),
                                     a[f"{key}_rejected_points"], int(c["rejected_points"]),
                                     int(c["covariance_repairs"]), float(c["seconds"]), c["timeline"])
    return TrackingResult(settings, PhantomDraw(**meta["phantom"]), rec, runs, float(meta["seconds"]))


def load_tracking(directory: str | Path) -> list[TrackingResult]:
    """Every seed's run saved in ``directory`` by :func:`save_tracking`, in the order they were saved."""
    d = Path(directory)
    doc = read_json(d / "track.json")
    return [_load_seed(d / f"track-seed{seed}.npz", doc) for seed in doc["seeds"]]


def format_fault_counts(summary: dict, rates: tuple[float, ...], faults: str) -> str:
    """What the UKF cases did with the injected faults: points rejected, repairs, late and reordered frames."""
    lines = [f"faults injected: {faults}"]
    for case in ("4", "5"):
        for r in rates:
            c = summary["cases"].get(case, {}).get(rate_key(r))
            if not c:
                continue
            tl = c.get("timeline", {})
            lines.append(f"case {case}, {rate_key(r)} Hz: {c['rejected_points']} points rejected, "
                         f"{c['covariance_repairs']} filter repairs/bypasses, {tl.get('rewinds', 0)} frames "
                         f"out of order (filter rewound), {tl.get('dropped_late', 0)} dropped as too late, "
                         f"max delay {1e3 * tl.get('max_delay_s', 0.0):.0f} ms")
    return "\n".join(lines)


def _num(x, fmt: str, scale: float = 1.0) -> str:
    """A statistic of the tracker's summary, formatted; "n/a" where it was not measured (None)."""
    return "n/a" if x is None else format(scale * x, fmt)


def format_tracker(tracker: dict) -> str:
    """The image tracker's line of ``track``: its errors against the plant's truth, detection and timing."""
    runs = tracker.get("per_seed", [tracker])
    lines = []
    for t in runs:
        if t["kind"] == "ultrasound" and "recording" in t:  # a replay: no truth to compare with
            lines.append(f"ultrasound volumes of {t['recording']}: {t['volumes']} at {t['volume_rate_hz']:g} Hz, "
                         f"{t['searched']} searched (the model's needle 1 cm in the tissue), needle found in "
                         f"{_num(t['found_rate'], '.1f', 100)} % of them, {t['gated']} gated; detection "
                         f"{_num(t['detect_ms'], '.1f')} ms median")
            continue
        if t["kind"] == "ultrasound":
            lines.append(f"ultrasound: {t['volumes']} volumes at {t['volume_rate_hz']:g} Hz; tip error "
                         f"{_num(t['tip_error_median_mm'], '.3f')} mm median, {_num(t['tip_error_p95_mm'], '.3f')} "
                         f"p95, gross failures (> 3 mm) {_num(t['gross_failure_rate'], '.1f', 100)} % in the "
                         f"predicted region ({_num(t['searched_fraction'], '.1f', 100)} % of the volume, "
                         f"{_num(t['detect_ms'], '.1f')} ms); whole volume: "
                         f"{_num(t['tip_error_median_mm_full'], '.3f')} mm, "
                         f"{_num(t['tip_error_p95_mm_full'], '.3f')} p95, "
                         f"{_num(t['gross_failure_rate_full'], '.1f', 100)} % ({_num(t['detect_full_ms'], '.1f')} ms)")
            continue
        if "recording" in t and t["kind"] == "points":  # points tracked elsewhere
            lines.append(f"points from {t['recording']}: {t['frames']} frames, "
                         f"{100 * t['detection_rate']:.1f} % of them with points")
            continue
        if "recording" in t:  # a replay: no truth to compare with
            lines.append(f"image tracker on {t['recording']}: {t['frames']} frames, needle found in "
                         f"{100 * t['detection_rate']:.1f} %, {t['full_frame_fallbacks']} full-frame fallbacks; "
                         f"frame {t['frame_ms']['median']:.2f} ms median")
            continue
        tip, pts, frame, full = t["tip_error_mm"], t["point_error_mm"], t["frame_ms"], t["full_frame_ms"]
        lines.append(f"image tracker: tip error {_num(tip['median'], '.3f')} mm median, {_num(tip['p95'], '.3f')} p95; "
                     f"points {_num(pts['median'], '.3f')} / {_num(pts['p95'], '.3f')} mm; detected in "
                     f"{_num(t['detection_rate'], '.1f', 100)} % of frames, {t['full_frame_fallbacks']} full-frame "
                     f"fallbacks, region {_num(t['roi_area_fraction'], '.1f', 100)} % of the pixels; frame "
                     f"{_num(frame['median'], '.2f')} ms median (full frame {_num(full['median'], '.2f')}); "
                     f"calibration {t['calibration_rms_px']:.3f} px RMS")
    return "\n".join(lines)


def format_table(summary: dict, rates: tuple[float, ...]) -> str:
    """Table II of a summary: mean ± std (mm) per case and rate; the paper's means in brackets."""
    keys = [rate_key(r) for r in rates]
    width = 26
    head = f"{'':<44}" + "".join(f"{'position error, ' + k + ' Hz':<{width}}" for k in keys) + \
        "".join(f"{'1 cm prediction, ' + k + ' Hz':<{width}}" for k in keys)
    lines = [head]
    for case, name in CASES.items():
        row = f"{case} {name:<42}"
        for name, idx in (("position_error_mm", 0), ("prediction_error_mm", 1)):
            for k, r in zip(keys, rates):
                stats = summary["cases"][str(case)][k][name]
                m, s = stats if stats is not None else (math.nan, math.nan)
                ref = PAPER_TABLE_II[case].get(int(r)) if float(r).is_integer() else None
                paper = f" [{ref[idx][0]:.1f}]" if ref else ""
                row += f"{f'{m:.2f} ± {s:.2f}{paper}':<{width}}"
        lines.append(row)
    lines.append("mean ± std over all frames, mm; [paper Table II mean]")
    return "\n".join(lines)
