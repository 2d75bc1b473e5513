"""The result of one targeting run: its figures, its summary, its files."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io.archive import from_dict, load_arrays, read_json, save_arrays, save_figure, write_json
from ..io.provenance import provenance
from ..sim.phantom import PhantomDraw
from .targeting_settings import TargetingSettings

__all__ = ["REACH_TOLERANCE_M", "TargetingResult", "run_name"]

#: A run reaches the target when its transversal error at the target depth is below this, m.
REACH_TOLERANCE_M = 1e-3


def run_name(settings: TargetingSettings) -> str:
    """File stem of a run: ``target-<controller>-<ukf|noukf>-<rate>hz-<motion>-seed<S>``, with ``-<scenario>``
    before the seed for a run of a named scenario."""
    s = settings
    scenario = f"-{s.scenario}" if s.scenario else ""
    return f"target-{s.controller}-{'ukf' if s.ukf else 'noukf'}-{s.rate_hz:g}hz-{s.motion}{scenario}-seed{s.seed}"


@dataclass(frozen=True)
class TargetingResult:
    """One targeting run: summary figures and time series (SI units).

    Attributes
    ----------
    settings : TargetingSettings
    phantom : PhantomDraw
    targeting_error_m : float
        Transversal distance true tip – target when the run ended, m.
    final_depth_error_m : float
        True tip depth minus target depth when the run ended, m (the run
        stops on the model tip's depth).
    reached : bool
        The target depth was reached with an error below :data:`REACH_TOLERANCE_M` (1 mm).
    end_reason : str
        "target depth reached" (the model tip reached the target depth),
        "time limit" (``time_limit_factor`` times the nominal insertion time),
        or "target unreachable within the tissue-stretch bound (6.0 mm)" (the bound in mm; see
        ``TargetingSettings.unreachable_after_s``; the robot then decelerates
        to rest within its limits, the stop recorded as "stopped" steps).
    series : dict of ndarray
        Per control period (see :data:`~mpc_needle.experiments.targeting_recorder.SERIES`):
        ``times_s``, ``base_positions_m``, ``base_velocity``
        (6), ``command`` (6), ``true_tips_m``, ``model_tips_m``,
        ``measured_tips_m``, ``true_offsets_m``, ``estimated_offsets_m``,
        ``true_targets_m`` (where the target truly is: it moves with the tissue when embedded),
        ``axis_distance_measured_m`` and ``axis_distance_model_m`` (the paper's
        Fig. 5 quantity), ``depth_m``, ``stretch_m`` (the phantom's, true,
        lateral stretch), ``model_stretch_m`` (the model's, which the guard
        bounds), ``model_stretch_moved_m`` (the model's after the robot's
        motion, before the estimator's update: what the commands did),
        ``stretch_lookahead_m`` (the model's after one period of the
        sent command), ``stretch_limited`` (the guard scaled the command),
        ``stretch_bound_active`` (the guard or the MPC's stretch constraints
        held the controller back), ``controller_ms`` (whole step),
        ``qp_iterations`` and ``qp_solve_ms`` (OSQP), and ``needle_points_m``
        (the phantom's needle at 40 arc lengths, (K, 40, 3)).
    qp_status : tuple of str
        Controller status per step ("solved", "fallback: …", "reactive",
        "reactive failed: stop", "stopped"; see
        :class:`~mpc_needle.control.protocol.StepRecord`).
    motion : dict
        Robot motion statistics (peaks, path, limits respected).
    target_m : ndarray
    cut_paths : tuple of (float, ndarray)
        The phantom's rest cut path (world, m) every ``CUT_PATH_EVERY`` control periods, with its time (s).
    seconds : float
        Wall time, s.
    estimation : dict
        The measurement timeline's counters (frames received, rewinds, late drops) and the
        UKF's log counters (rejected points, repairs); empty without the UKF.
    tracker : dict
        The image tracker's or the ultrasound detector's statistics against the plant's truth
        (``tracker_kind = "images"`` or ``"ultrasound"``; the summary's ``"tracker"`` or ``"ultrasound"``), else {}.
    perception_floor_m : float
        At the end, across the surface normal: the error of the controller's estimate of the tip (the model tip
        plus the tip correction) relative to its estimate of the target (its last measurement), m.  Had the
        controller put its estimate of the tip exactly on its aim, the true tip would still have missed by this
        much (issue 28's perception floor; ``sims/aim_floor.py``).  0 for an oracle run.  NaN where unknown.

    Examples
    --------
    Made by :func:`~mpc_needle.experiments.targeting.run_targeting`; ``save`` writes it and ``load`` reads it
    back, with the same figures:

    >>> import tempfile
    >>> import mpc_needle as mn
    >>> run = mn.run_targeting(mn.TargetingSettings(controller="reactive", motion="still", target_depth_m=0.02,
    ...                                             target_lateral_m=0.001, seed=0))
    >>> with tempfile.TemporaryDirectory() as out:
    ...     npz, sidecar = run.save(out, figures=False)   # time series, and the JSON summary with provenance
    ...     again = mn.TargetingResult.load(sidecar)
    >>> again.summary()["targeting_error_mm"] == run.summary()["targeting_error_mm"]
    True
    >>> fig = run.plot()                                  # paper Fig. 5, a matplotlib Figure (nothing is shown)
    """

    settings: TargetingSettings
    phantom: PhantomDraw
    targeting_error_m: float
    final_depth_error_m: float
    reached: bool
    end_reason: str
    series: dict
    qp_status: tuple
    motion: dict
    target_m: np.ndarray
    cut_paths: tuple
    seconds: float
    estimation: dict = field(default_factory=dict)
    tracker: dict = field(default_factory=dict)
    perception_floor_m: float = float("nan")

    @property
    def name(self) -> str:
        """File stem of the run (see :func:`run_name`)."""
        return run_name(self.settings)

    def _obstacle(self) -> dict:
        """``min_obstacle_clearance_mm`` and ``clearance_violation_steps`` (control periods below the required
        clearance); both null without an obstacle."""
        s = self.settings
        c = np.asarray(self.series.get("obstacle_clearance_m", []), float)
        if s.obstacle_radius_m <= 0.0 or not np.any(np.isfinite(c)):  # none, or the needle never went in
            return {"min_obstacle_clearance_mm": None, "clearance_violation_steps": None}
        return {"min_obstacle_clearance_mm": round(float(c.min()) * 1e3, 4),
                "clearance_violation_steps": int(np.sum(c < s.obstacle_clearance_m))}

    @property
    def success(self) -> bool:
        """Success as the suite counts it: all three of the target depth reached with an error below
        :data:`REACH_TOLERANCE_M` (:attr:`reached`), no control period inside the obstacle's clearance, and the
        plant's (true) lateral tissue stretch within the run's bound in every period."""
        if not self.reached:
            return False
        violations = self._obstacle()["clearance_violation_steps"]
        stretch = np.asarray(self.series["stretch_m"], float)
        return not violations and bool(np.all(stretch <= self.settings.max_stretch_m))

    def summary(self) -> dict:
        """The ``--json`` object of ``mpc-needle target`` (``success``: see :attr:`success`)."""
        s = self.series
        ms = s["controller_ms"]
        counts: dict = {}
        for st in self.qp_status:
            counts[st] = counts.get(st, 0) + 1
        err_model = np.linalg.norm(s["model_tips_m"] - s["measured_tips_m"], axis=1)
        err_model = err_model[np.isfinite(err_model)]  # frames where the tracker lost the needle have no tip
        out = {
            "targeting_error_mm": round(self.targeting_error_m * 1e3, 4),
            "reached": bool(self.reached),
            "success": self.success,
            "end_reason": self.end_reason,
            "max_tissue_stretch_mm": round(float(np.max(s["stretch_m"])) * 1e3, 4),
            "max_model_stretch_mm": round(float(np.max(s["model_stretch_m"])) * 1e3, 4),
            "stretch_bound_mm": round(self.settings.max_stretch_m * 1e3, 4),
            "stretch_limited_steps": int(np.sum(s["stretch_limited"])),
            "stretch_bound_active_steps": int(np.sum(s["stretch_bound_active"])),
            "controller_ms": {"median": round(float(np.median(ms)), 4), "p95": round(float(np.percentile(ms, 95)), 4)},
            "qp_status_counts": counts,
            "limits_respected": bool(self.motion["limits_respected"]),
            "clipped_commands": int(self.motion["clipped_commands"]),
            "nonfinite_commands": int(self.motion["nonfinite_commands"]),
            "ruckig_errors": int(self.motion["ruckig_errors"]),
            "braked_ticks": int(self.motion.get("braked_ticks", 0)),
            "final_depth_error_mm": round(self.final_depth_error_m * 1e3, 4),
            "perception_floor_mm": (round(self.perception_floor_m * 1e3, 4) if math.isfinite(self.perception_floor_m)
                                    else None),
            "base_path_length_mm": round(self.motion["path_length_m"] * 1e3, 3),
            "peak_velocity": [round(x, 6) for x in self.motion["peak_velocity"]],
            "peak_acceleration": [round(x, 6) for x in self.motion["peak_acceleration"]],
            "peak_jerk": [round(x, 5) for x in self.motion["peak_jerk"]],
            "model_tip_error_mm": [round(float(np.mean(err_model)) * 1e3, 4), round(float(np.std(err_model)) * 1e3, 4)]
            if len(err_model) else [None, None],
            "duration_s": round(float(s["times_s"][-1]), 3),
            "controller": self.settings.controller, "ukf": self.settings.ukf and not self.settings.oracle,
            "oracle": self.settings.oracle, "rate_hz": self.settings.rate_hz,
            "motion": self.settings.motion, "seed": self.settings.seed, "phantom": self.phantom.to_dict(),
            "seconds": round(self.seconds, 3),
            "scenario": self.settings.scenario or None,
            **self._obstacle(),
        }
        if self.settings.faults.active:
            out["faults"] = self.estimation
        if self.tracker:
            out["ultrasound" if self.tracker.get("kind") == "ultrasound" else "tracker"] = self.tracker
        return out

    # ------------------------------------------------------------------ figures
    def plot(self, ax=None, kind: str = "fig5"):
        """A figure of the run: ``"fig5"`` (paper Fig. 5, ``ax``: one axes), ``"paths"`` (two axes) or
        ``"velocity"`` (two axes).  Returns the figure."""
        from ..plotting import targeting as plots

        if kind == "fig5":
            return plots.plot_axis_distance([self], ax=ax)
        if kind == "paths":
            return plots.plot_paths(self, ax=ax)
        if kind == "velocity":
            return plots.plot_robot_velocity(self, ax=ax)
        raise ValueError(f"kind must be fig5, paths or velocity, not {kind!r}")

    # -------------------------------------------------------------------- files
    def save(self, out_dir: str | Path, figures: bool = True) -> list[Path]:
        """Write ``<name>.npz`` (time series, cut paths), ``<name>.json`` (summary, settings, result,
        provenance) and, with ``figures``, ``<name>-fig5.png``, ``<name>-paths.png`` and
        ``<name>-velocity.png``.  Returns the paths."""
        out = Path(out_dir)
        name = self.name
        cut_t = np.array([t for t, _ in self.cut_paths])
        cut_n = np.array([len(p) for _, p in self.cut_paths], dtype=int)
        cut_p = np.concatenate([p for _, p in self.cut_paths]) if self.cut_paths else np.zeros((0, 3))
        written = [save_arrays(out / f"{name}.npz", {
            "target_m": self.target_m, "qp_status": np.array(self.qp_status, dtype=str),
            "cut_path_times_s": cut_t, "cut_path_counts": cut_n, "cut_path_points_m": cut_p, **self.series})]
        doc = {"summary": self.summary(), "settings": self.settings.to_dict(), "motion": self.motion,
               "result": {"targeting_error_m": self.targeting_error_m, "final_depth_error_m": self.final_depth_error_m,
                          "reached": bool(self.reached), "end_reason": self.end_reason, "seconds": self.seconds,
                          "phantom": self.phantom.to_dict(), "estimation": self.estimation,
                          "tracker": self.tracker,
                          "perception_floor_m": (self.perception_floor_m if math.isfinite(self.perception_floor_m)
                                                 else None)},
               "provenance": provenance()}
        written.append(write_json(out / f"{name}.json", doc))
        if figures:
            written += [save_figure(self.plot(kind=kind), out / f"{name}-{kind}.png")
                        for kind in ("fig5", "paths", "velocity")]
        return written

    @classmethod
    def load(cls, path: str | Path) -> "TargetingResult":
        """Read a run written by :meth:`save`: its ``<name>.json`` (or the ``.npz`` beside it)."""
        p = Path(path).with_suffix(".json")
        doc = read_json(p)
        arrays = load_arrays(p.with_suffix(".npz"))
        res = doc["result"]
        cut_t, cut_n, cut_p = arrays.pop("cut_path_times_s"), arrays.pop("cut_path_counts"), \
            arrays.pop("cut_path_points_m")
        bounds = np.r_[0, np.cumsum(cut_n)]
        cuts = tuple((float(t), cut_p[a:b]) for t, a, b in zip(cut_t, bounds[:-1], bounds[1:]))
        target = arrays.pop("target_m")
        statuses = tuple(str(x) for x in arrays.pop("qp_status"))
        return cls(from_dict(TargetingSettings, doc["settings"]), PhantomDraw(**res["phantom"]),
                   res["targeting_error_m"], res["final_depth_error_m"], res["reached"], res["end_reason"], arrays,
                   statuses, doc["motion"], target, cuts, res["seconds"], res.get("estimation", {}),
                   res.get("tracker", {}), _number(res.get("perception_floor_m")))

    @staticmethod
    def find(directory: str | Path) -> list[Path]:
        """The runs saved in ``directory`` (their JSON files), sorted by name."""
        return sorted(p for p in Path(directory).glob("target-*.json") if p.with_suffix(".npz").is_file())


def _number(value) -> float:
    """A float read from JSON, NaN for null or absent (files written before the field existed)."""
    return float("nan") if value is None else float(value)
