"""The controller comparison (``mpc-needle compare``): reactive vs predictive, UKF on/off, 30/1 Hz, per motion.

Every configuration runs the same seeds (same phantoms, same camera noise), so
the table compares controllers on identical trials.  The trials run on the
sweep engine (:func:`~mpc_needle.experiments.sweep.run_trials`: one process
pool, one failure path, one :class:`~mpc_needle.experiments.sweep.TrialRecord`
per trial); the numbers do not depend on the number of workers.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io.archive import from_dict, load_arrays, read_json, save_arrays, save_figure, write_json
from ..io.provenance import provenance, to_jsonable
from ..model.robot_params import load_robot
from .comparison_settings import ComparisonSettings
from .progress import progress
from .sweep import TrialRecord, run_trials
from .sweep_spec import Trial
from .targeting_settings import TargetingSettings

__all__ = ["ComparisonSettings", "ComparisonResult", "run_comparison", "format_markdown", "suite_summary",
           "paired_differences", "verdict", "config_key", "trial_success", "FIG5_SERIES"]

#: Series kept from every trial, for Fig. 5 (one panel per configuration, a curve pair per seed).
FIG5_SERIES = ("depth_m", "axis_distance_model_m", "axis_distance_measured_m")


def config_key(trial: dict) -> tuple:
    """(scenario, motion, controller, ukf, rate_hz) of a trial's row: the configuration it belongs to
    (scenario "" outside a suite)."""
    controller = "oracle" if trial.get("oracle") else trial["controller"]
    return (trial.get("scenario") or "", trial["motion"], controller, trial["ukf"], trial["rate_hz"])


def _trial(settings: TargetingSettings) -> Trial:
    point = (("scenario", settings.scenario), ("motion", settings.motion), ("controller", settings.controller),
             ("ukf", settings.ukf), ("rate_hz", settings.rate_hz)) + ((("oracle", True),) if settings.oracle else ())
    return Trial.of(settings, point, ("controller_ms", *FIG5_SERIES))


def _row(rec: TrialRecord) -> dict:
    """A trial of ``compare.json``: the run's summary, or its grid keys, seed and error."""
    if rec.status != "ok":
        return {k: rec.keys[k] for k in ("scenario", "controller", "ukf", "rate_hz", "motion", "seed")} | \
            {"oracle": bool(rec.keys.get("oracle", False)), "error": rec.error}
    return dict(rec.summary)


def _configuration(key: tuple, g: list[dict], steps_ms: np.ndarray, failed: int, robot: str) -> dict:
    err = np.array([r["targeting_error_mm"] for r in g])
    stretch = np.array([r["max_tissue_stretch_mm"] for r in g])
    tip_err = [r["model_tip_error_mm"][0] for r in g if r["model_tip_error_mm"][0] is not None]  # None: no frame
    statuses: dict = {}
    for r in g:
        for k, v in r["qp_status_counts"].items():
            statuses[k] = statuses.get(k, 0) + v
    return {
        "scenario": key[0], "motion": key[1], "controller": key[2], "ukf": key[3], "rate_hz": key[4],
        "seeds": len(g),
        "targeting_error_mm": {"mean": float(err.mean()), "std": float(err.std()), "median": float(np.median(err)),
                               "max": float(err.max())},
        "success_rate": float(np.mean([trial_success(r) for r in g])),
        "failed_trials": failed,
        "reached_depth": int(sum(r["end_reason"] == "target depth reached" for r in g)),
        "max_tissue_stretch_mm": {"mean": float(stretch.mean()), "max": float(stretch.max())},
        **_past_bound(g),
        "base_path_length_mm": float(np.mean([r["base_path_length_mm"] for r in g])),
        "peak_velocity": np.max([r["peak_velocity"] for r in g], axis=0).tolist(),
        "peak_acceleration": np.max([r["peak_acceleration"] for r in g], axis=0).tolist(),
        "peak_jerk": np.max([r["peak_jerk"] for r in g], axis=0).tolist(),
        "limits_respected": bool(all(r["limits_respected"] for r in g)),
        "model_tip_error_mm": float(np.mean(tip_err)) if tip_err else None,
        "controller_ms": {"median": float(np.median(steps_ms)), "p95": float(np.percentile(steps_ms, 95))},
        "clipped_commands": int(sum(r["clipped_commands"] for r in g)),
        "ruckig_errors": int(sum(r["ruckig_errors"] for r in g)),
        "peak_fraction_of_limit": _peak_fractions(g, robot),
        "qp_status_counts": statuses,
        **_clearance(g),
        **_sensing(g),
        **_perception_floor(g),
    }


def _perception_floor(rows: list[dict]) -> dict:
    """The mean perception floor of a configuration's trials, mm (``perception_floor_mm`` of their summaries;
    :attr:`~mpc_needle.experiments.targeting_result.TargetingResult.perception_floor_m`); empty if a row lacks
    it (results of earlier versions)."""
    floors = [r.get("perception_floor_mm") for r in rows]
    if any(f is None for f in floors):
        return {}
    return {"perception_floor_mm": float(np.mean(floors))}


#: Rule 2 (issue 28): a reactive mean error within this factor of the floor asks the predictive controller for
#: non-inferiority; above it, for closing at least :data:`RULE2_GAP_CLOSED` of the gap to the floor.
RULE2_NEAR_FLOOR = 1.5
RULE2_GAP_CLOSED = 0.5
#: The smallest paired difference (mm) that counts against the predictive controller whatever its SE (rule 2).
RULE2_MARGIN_MM = 0.05


def _standard_error(d: np.ndarray) -> float:
    """Standard error of the mean of paired differences: std (n - 1) / √n."""
    return float(np.std(d, ddof=1) / np.sqrt(len(d)))


def rule2(configs: list[dict], paired: dict) -> list[dict]:
    """Issue 28's rule 2 per (UKF, rate) of a group with an oracle configuration: the floor is the larger of the
    oracle's mean error and the perception floor (the mean over both controllers' trials there); where reactive's
    mean is within :data:`RULE2_NEAR_FLOOR` of it the predictive controller must be non-inferior (mean paired
    difference predictive − reactive <= max(2 SE, :data:`RULE2_MARGIN_MM`)), above it it must close at least
    :data:`RULE2_GAP_CLOSED` of the gap (reactive − predictive) / (reactive − floor).  One dict per check, with
    the figures (mm) and ``passed``; empty without an oracle configuration."""
    oracle = next((c for c in configs if c["controller"] == "oracle"), None)
    if oracle is None:
        return []
    by = {(c["controller"], c["ukf"], c["rate_hz"]): c for c in configs}
    out = []
    for (_, _, u, r), d in paired.items():
        pr, re = by.get(("predictive", u, r)), by.get(("reactive", u, r))
        if pr is None or re is None or len(d) < 2:
            continue
        perception = [c["perception_floor_mm"] for c in (pr, re) if "perception_floor_mm" in c]
        floor = max([oracle["targeting_error_mm"]["mean"], *([float(np.mean(perception))] if perception else [])])
        m_re, m_pr = re["targeting_error_mm"]["mean"], pr["targeting_error_mm"]["mean"]
        row = {"ukf": u, "rate_hz": r, "floor_mm": floor, "oracle_mm": oracle["targeting_error_mm"]["mean"],
               "perception_floor_mm": float(np.mean(perception)) if perception else None,
               "reactive_mm": m_re, "predictive_mm": m_pr}
        if m_re <= RULE2_NEAR_FLOOR * floor:
            se = _standard_error(d)
            row.update(test="non-inferior", difference_mm=float(np.mean(d)),
                       allowed_mm=max(2 * se, RULE2_MARGIN_MM))
            row["passed"] = row["difference_mm"] <= row["allowed_mm"]
        else:
            closed = (m_re - m_pr) / (m_re - floor)
            row.update(test="closes the gap", gap_closed=float(closed), passed=bool(closed >= RULE2_GAP_CLOSED))
        out.append(row)
    return out


def _rule2_text(checks: list[dict]) -> str:
    """The verdict's sentence on rule 2 (see :func:`rule2`); "" without checks."""
    parts = []
    for c in checks:
        head = (f"UKF {'on' if c['ukf'] else 'off'} at {c['rate_hz']:g} Hz: floor {c['floor_mm']:.2f} mm (oracle "
                f"{c['oracle_mm']:.2f}" + (f", perception {c['perception_floor_mm']:.2f}"
                                           if c["perception_floor_mm"] is not None else "") + ")")
        if c["test"] == "non-inferior":
            parts.append(f"{head}, reactive within {RULE2_NEAR_FLOOR:g}× of it: predictive non-inferior "
                         f"({c['difference_mm']:+.2f} mm against {c['allowed_mm']:.2f}) "
                         f"{'met' if c['passed'] else 'NOT met'}")
        else:
            parts.append(f"{head}, reactive above {RULE2_NEAR_FLOOR:g}× of it: predictive closes "
                         f"{100 * c['gap_closed']:.0f} % of the gap (≥ {100 * RULE2_GAP_CLOSED:.0f} %) "
                         f"{'met' if c['passed'] else 'NOT met'}")
    return ("rule 2: " + "; ".join(parts)) if parts else ""


def trial_success(row: dict) -> bool:
    """Whether a trial's summary is a success: the target reached within 1 mm, no period inside the obstacle's
    clearance, the phantom's stretch within its bound (the summary's ``success``; summaries of earlier versions
    have none, and it is computed from their ``reached``, ``clearance_violation_steps``,
    ``max_tissue_stretch_mm`` and ``stretch_bound_mm``)."""
    if "success" in row:
        return bool(row["success"])
    bound, stretch = row.get("stretch_bound_mm"), row.get("max_tissue_stretch_mm")
    past = bound is not None and stretch is not None and stretch > bound
    return bool(row["reached"]) and not (row.get("clearance_violation_steps") or 0) and not past


def _past_bound(rows: list[dict]) -> dict:
    """The trials whose phantom stretch went past their safety bound (``max_tissue_stretch_mm`` above
    ``stretch_bound_mm``; the bound guards the model's stretch, not the phantom's), and the configuration's bound
    (mm; its trials differ only in the seed, so they share it); empty if a row lacks either (results of earlier
    versions)."""
    if any(r.get("stretch_bound_mm") is None or r.get("max_tissue_stretch_mm") is None for r in rows):
        return {}
    return {"stretch_past_bound_trials": int(sum(r["max_tissue_stretch_mm"] > r["stretch_bound_mm"] for r in rows)),
            "stretch_bound_mm": rows[0]["stretch_bound_mm"]}


#: A configuration whose mean error is within this factor of the sensing floor it is stated with is said to be
#: at the floor.
AT_FLOOR = 1.25


def _sensing(rows: list[dict]) -> dict:
    """The sensing floor of a configuration, from the image tracker's figures of its trials (each over all the
    trial's frames; :func:`~mpc_needle.sim.image_pipeline.lateral_tip_errors`), averaged over the trials that
    have them, mm: ``tracker_tip_lateral_bias_mm``, the length of the mean tip error across the insertion axis
    (the systematic part, the floor), and ``tracker_tip_lateral_error_mm``, the median error per frame; with
    ``tracker_floor_trials``, how many trials had them.  Empty if none did (the point tracker, results of
    earlier versions, or the needle never found)."""
    figures = []
    for r in rows:
        t = r.get("tracker") or {}
        e, b = (t.get("tip_lateral_error_mm") or {}).get("median"), t.get("tip_lateral_bias_mm")
        if e is not None and b is not None:
            figures.append((e, b))
    if not figures:
        return {}
    e, b = np.mean(figures, axis=0)
    return {"tracker_tip_lateral_error_mm": float(e), "tracker_tip_lateral_bias_mm": float(b),
            "tracker_floor_trials": len(figures)}


def _floor_text(configs: list[dict]) -> str:
    """The verdict's sentence on the sensing floor (see :func:`_sensing`): the floor averaged over the
    configurations that have one, the configurations whose mean error is within :data:`AT_FLOOR` of that
    stated floor, and the trials left out for want of figures; "" without a floor."""
    have = [c for c in configs if "tracker_tip_lateral_bias_mm" in c]
    if not have:
        return ""
    floor = float(np.mean([c["tracker_tip_lateral_bias_mm"] for c in have]))
    per_frame = float(np.mean([c["tracker_tip_lateral_error_mm"] for c in have]))
    text = (f"sensing floor: the image tracker's mean tip error across the insertion axis was {floor:.2f} mm long "
            f"(its systematic part; the median error per frame was {per_frame:.2f} mm), so a controller that puts "
            "the tracked tip on the target leaves the true tip about that far off on average, less only where "
            "other errors cancel it")
    at = [c for c in have if c["targeting_error_mm"]["mean"] <= AT_FLOOR * floor]
    if at:
        text += (f"; within {AT_FLOOR:g}× of it: " + ", ".join(
            f"{c['controller']} (UKF {'on' if c['ukf'] else 'off'}, {c['rate_hz']:g} Hz, "
            f"{c['targeting_error_mm']['mean']:.2f} mm)" for c in at))
    missing = sum(c["seeds"] for c in configs) - sum(c["tracker_floor_trials"] for c in have)
    if missing:
        text += f" ({missing} trials without the tracker's figures left out)"
    return text


def _clearance(rows: list[dict]) -> dict:
    """Obstacle figures of a configuration: the trials with a clearance violation, the periods in violation and
    the smallest clearance (mm); empty without an obstacle."""
    steps = [r.get("clearance_violation_steps") for r in rows]
    if any(v is None for v in steps):
        return {}
    return {"clearance_violation_trials": int(sum(v > 0 for v in steps)),
            "clearance_violation_steps": int(sum(steps)),
            "min_obstacle_clearance_mm": float(min(r["min_obstacle_clearance_mm"] for r in rows))}


def _peak_fractions(rows: list[dict], robot: str) -> dict:
    """Largest peak velocity, acceleration and jerk over the trials, as fractions of the limits (max over axes)."""
    p = load_robot(robot)
    out = {}
    for key, lim in (("velocity", p.max_velocity), ("acceleration", p.max_acceleration), ("jerk", p.max_jerk)):
        peak = np.max([r[f"peak_{key}"] for r in rows], axis=0)
        out[key] = float(np.max(peak / np.array(lim)))
    return out


@dataclass(frozen=True)
class ComparisonResult:
    """Every configuration of a comparison, aggregated over its seeds.

    Attributes
    ----------
    configurations : list of dict
        Per (scenario, motion, controller, UKF, rate): targeting error (mean, std, median, max, mm), success rate,
        stretch (the phantom's, mm; and ``stretch_past_bound_trials``, the trials where it went past
        ``stretch_bound_mm``, the safety bound the guard keeps the model's stretch within), base path, peaks,
        model tip error, controller step time (median, p95 over all steps, ms), QP statuses, and with the image
        tracker the length of its mean tip error across the insertion axis (``tracker_tip_lateral_bias_mm``:
        the sensing floor), its median error per frame and the trials these come from (see :func:`_sensing`
        and :func:`format_markdown`).
    trials : list of dict
        Every trial's summary (or its error), in trial order.
    failed_trials : list of dict
    settings : dict
        The :class:`ComparisonSettings`, JSON-ready.
    provenance : dict
    series : dict
        ``(scenario, motion, controller, ukf, rate_hz, seed) -> {series}`` of every finished trial, for Fig. 5.
    """

    configurations: list
    trials: list
    failed_trials: list
    settings: dict
    provenance: dict
    series: dict = field(default_factory=dict)

    def summary(self) -> list[dict]:
        """The configurations (the ``--json`` output of ``compare``)."""
        return self.configurations

    def errors_by_configuration(self) -> dict[str, list[float]]:
        """Targeting errors (mm) of the finished trials, per configuration label."""
        groups: dict = {}
        for t in self.trials:
            if "error" in t:
                continue
            who = "oracle" if t.get("oracle") else t["controller"][:4]
            key = f"{t.get('scenario') or t['motion']} {who} {'ukf' if t['ukf'] else 'no-ukf'} " \
                  f"{t['rate_hz']:g}Hz"
            groups.setdefault(key, []).append(t["targeting_error_mm"])
        return groups

    def groups(self) -> list[tuple[str, str]]:
        """The (scenario, motion) pairs of the series, sorted: one Fig. 5 each."""
        return sorted({key[:2] for key in self.series})

    def plot(self, ax=None, motion: str | None = None, scenario: str | None = None):
        """Paper Fig. 5 of one motion or scenario (default the first) as small multiples, one panel per
        configuration with every seed (:func:`~mpc_needle.plotting.comparison.plot_fig5`), or with
        ``motion="errors"`` a box plot of the targeting errors.  ``ax``: the axes (one per configuration; one
        for the box plot) or None; returns the figure."""
        if motion == "errors":
            from ..plotting.distributions import plot_error_distribution

            return plot_error_distribution(self.errors_by_configuration(), ax=ax)
        from ..plotting.comparison import plot_fig5

        groups = [g for g in self.groups() if (scenario is None or g[0] == scenario)
                  and (motion is None or g[1] == motion)] or [(scenario or "", motion or "manual")]
        return plot_fig5(self, groups[0][1], ax=ax, scenario=groups[0][0])

    def save(self, out_dir: str | Path, figures: bool = True) -> list[Path]:
        """Write ``compare.md``, ``compare.json``, the Fig. 5 series of every trial (``compare_series.npz``,
        their keys in ``compare.json``), ``fig5_<motion>.png`` per motion or ``fig5_<scenario>.png`` per
        scenario, and per scenario of a suite ``summary_<scenario>.png``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        md = out / "compare.md"
        md.write_text(format_markdown(self) + "\n")
        keys = sorted(self.series, key=lambda k: tuple(map(str, k)))
        doc = {"configurations": self.configurations, "trials": self.trials, "failed_trials": self.failed_trials,
               "settings": self.settings, "provenance": self.provenance,
               "fig5_series_keys": [list(k) for k in keys]}
        written = [md, write_json(out / "compare.json", doc),
                   save_arrays(out / "compare_series.npz",
                               {f"{i}/{name}": np.asarray(v) for i, k in enumerate(keys)
                                for name, v in self.series[k].items()})]
        if figures:
            from ..plotting.comparison import plot_scenario_summary

            for sc, motion in self.groups():
                written.append(save_figure(self.plot(motion=motion, scenario=sc), out / f"fig5_{sc or motion}.png"))
                if sc:
                    written.append(save_figure(plot_scenario_summary(self, sc), out / f"summary_{sc}.png"))
        return written

    @classmethod
    def load(cls, directory: str | Path) -> "ComparisonResult":
        """Read ``compare.json`` written by :meth:`save`."""
        directory = Path(directory)
        doc = read_json(directory / "compare.json")
        if "fig5_series_keys" in doc:
            arrays = load_arrays(directory / "compare_series.npz")
            series = {tuple(k): {name: arrays[f"{i}/{name}"] for name in FIG5_SERIES if f"{i}/{name}" in arrays}
                      for i, k in enumerate(doc["fig5_series_keys"])}
        else:  # files of earlier versions: the series inline, keyed without the scenario (and seed 0 only)
            series = {}
            for s in doc.get("fig5_series", []):
                k = tuple(s["key"])
                k = ("", *k, 0) if len(k) == 4 else ("", *k) if len(k) == 5 else k
                series[k] = {n: np.asarray(v) for n, v in s.items() if n != "key"}
        configs = [{"scenario": "", **c} for c in doc["configurations"]]
        return cls(configs, doc["trials"], doc["failed_trials"], doc["settings"], doc["provenance"], series)

    def comparison_settings(self) -> ComparisonSettings:
        """The settings the comparison ran with."""
        return from_dict(ComparisonSettings, self.settings)


def run_comparison(settings: ComparisonSettings | None = None, quiet: bool = False) -> ComparisonResult:
    """Run every trial on the sweep engine and aggregate per configuration (``quiet``: no progress bar)."""
    s = settings or ComparisonSettings()
    trials = [_trial(t) for t in s.trials()]
    order = {t.trial_id: i for i, t in enumerate(trials)}
    records: list[TrialRecord | None] = [None] * len(trials)
    with progress(len(trials), quiet, "compare") as bar:
        def done(rec: TrialRecord) -> None:
            records[order[rec.trial_id]] = rec
            bar.update(1)
            bar.set_postfix(failed=sum(1 for r in records if r is not None and r.status != "ok"))

        run_trials(trials, done, workers=min(s.workers, os.cpu_count() or 1, len(trials)))
    rows = [_row(r) for r in records]
    failed = [r for r in rows if "error" in r]
    configs = []
    for key, group in itertools.groupby(zip(rows, records), key=lambda rr: config_key(rr[0])):
        pairs = [(row, rec) for row, rec in group if rec.status == "ok"]
        if not pairs:
            continue
        steps_ms = np.concatenate([rec.series["controller_ms"][:-1] for _, rec in pairs])
        n_failed = sum(1 for r in failed if config_key(r) == key)
        robot = next((sc.robot for sc in s.suite if sc.scenario == key[0]), s.base.robot)
        configs.append(_configuration(key, [row for row, _ in pairs], steps_ms, n_failed, robot))
    series = {(*config_key(r), r["seed"]): {k: rec.series[k] for k in FIG5_SERIES}
              for r, rec in zip(rows, records) if rec.status == "ok" and all(k in rec.series for k in FIG5_SERIES)}
    return ComparisonResult(configs, rows, failed, to_jsonable(s), provenance(), series)


def paired_differences(trials: list[dict]) -> dict[tuple, np.ndarray]:
    """Predictive minus reactive targeting error (mm) per (scenario, motion, UKF, rate), over the seeds both
    finished, in seed order."""
    errs: dict = {}
    for t in trials:
        if "error" not in t:
            sc, m, c, u, r = config_key(t)
            errs[(sc, m, u, r, c, t["seed"])] = t["targeting_error_mm"]
    out: dict = {}
    for (sc, m, u, r, c, sd), e in sorted(errs.items(), key=lambda kv: (*map(str, kv[0][:5]), kv[0][5])):
        other = errs.get((sc, m, u, r, "reactive", sd))
        if c == "predictive" and other is not None:
            out.setdefault((sc, m, u, r), []).append(e - other)
    return {k: np.array(v) for k, v in out.items()}


def _table(configs: list[dict]) -> list[str]:
    lines = ["| motion | controller | UKF | imaging | error (mm) mean ± std | median | max | success | "
             "max stretch (mm) | base path (mm) | peak v / a / j (of limit) | model tip error (mm) | "
             "controller ms median / p95 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in configs:
        e = c["targeting_error_mm"]
        lines.append(
            f"| {c['motion']} | {c['controller']} | {'on' if c['ukf'] else 'off'} | {c['rate_hz']:g} Hz | "
            f"{e['mean']:.2f} ± {e['std']:.2f} | {e['median']:.2f} | {e['max']:.2f} | "
            f"{100 * c['success_rate']:.0f} % | "
            f"{c['max_tissue_stretch_mm']['mean']:.2f} (max {c['max_tissue_stretch_mm']['max']:.2f}) | "
            f"{c['base_path_length_mm']:.1f} | {c['peak_fraction_of_limit']['velocity']:.2f} / "
            f"{c['peak_fraction_of_limit']['acceleration']:.2f} / {c['peak_fraction_of_limit']['jerk']:.2f}"
            f"{'' if c['limits_respected'] else ' EXCEEDED'} | "
            f"{'–' if c['model_tip_error_mm'] is None else format(c['model_tip_error_mm'], '.2f')} | "
            f"{c['controller_ms']['median']:.2f} / {c['controller_ms']['p95']:.2f} |")
    return lines


def _paired_table(paired: dict) -> list[str]:
    lines = ["Paired difference predictive − reactive over the same seeds (negative: predictive closer; SE = std / "
             "√n, std with n − 1):", "",
             "| motion | UKF | imaging | seeds | difference (mm) mean ± std | SE | predictive better |",
             "|---|---|---|---|---|---|---|"]
    for (_, m, u, r), d in paired.items():
        sd, se = (f"{np.std(d, ddof=1):.2f}", f"{np.std(d, ddof=1) / np.sqrt(len(d)):.2f}") if len(d) > 1 \
            else ("–", "–")  # one seed: no spread
        lines.append(f"| {m} | {'on' if u else 'off'} | {r:g} Hz | {len(d)} | {np.mean(d):+.2f} ± {sd} | {se} | "
                     f"{int(np.sum(d < 0))} of {len(d)} |")
    return lines


def verdict(configs: list[dict], paired: dict) -> str:
    """One paragraph on a group of configurations, written from its numbers: per UKF setting and rate, the two
    controllers' mean errors and success rates, the paired difference and whether it exceeds two standard
    errors; the obstacle's clearance violations and the trials whose phantom stretch went past the safety bound;
    the sensing floor (the length of the image tracker's mean tip error, and the configurations within
    :data:`AT_FLOOR` of it); and whether every trial reached the target."""
    by = {(c["controller"], c["ukf"], c["rate_hz"]): c for c in configs}
    parts = []
    for (_, _, u, r), d in paired.items():
        pr, re = by.get(("predictive", u, r)), by.get(("reactive", u, r))
        if pr is None or re is None:
            continue
        head = (f"UKF {'on' if u else 'off'} at {r:g} Hz: predictive {pr['targeting_error_mm']['mean']:.2f} mm "
                f"({100 * pr['success_rate']:.0f} % success) against reactive "
                f"{re['targeting_error_mm']['mean']:.2f} mm ({100 * re['success_rate']:.0f} %)")
        if len(d) < 2:  # one seed: no spread, no verdict
            parts.append(f"{head}, one seed: no verdict")
            continue
        se = _standard_error(d)
        m = float(np.mean(d))
        call = ("predictive closer" if m < 0 else "predictive farther") if abs(m) > 2 * se else "no clear difference"
        parts.append(f"{head}, paired {m:+.2f} ± {se:.2f} (SE) mm: {call}")
    hit = [c for c in configs if "clearance_violation_trials" in c]
    if hit:
        parts.append("obstacle clearance violated in " + ", ".join(
            f"{c['clearance_violation_trials']} of {c['seeds']} {c['controller']} trials (UKF "
            f"{'on' if c['ukf'] else 'off'}, {c['rate_hz']:g} Hz; closest {c['min_obstacle_clearance_mm']:.2f} mm)"
            for c in hit))
    past = [c for c in configs if c.get("stretch_past_bound_trials")]
    if past:
        parts.append("the phantom's true tissue stretch went past the safety bound, which guards the model's "
                     "stretch, in " + ", ".join(
                         f"{c['stretch_past_bound_trials']} of {c['seeds']} {c['controller']} trials (UKF "
                         f"{'on' if c['ukf'] else 'off'}, {c['rate_hz']:g} Hz; bound {c['stretch_bound_mm']:g} mm, "
                         f"largest {c['max_tissue_stretch_mm']['max']:.2f} mm)" for c in past))
    floor = _floor_text(configs)
    if floor:
        parts.append(floor)
    checks = _rule2_text(rule2(configs, paired))
    if checks:
        parts.append(checks)
    failed = sum(c.get("failed_trials", 0) for c in configs)
    every = all(c["success_rate"] == 1.0 for c in configs) and not failed
    tail = "Every trial reached the target (< 1 mm)." if every else \
        "Not every trial reached the target (< 1 mm): " + ", ".join(
            f"{c['controller']} UKF {'on' if c['ukf'] else 'off'} {c['rate_hz']:g} Hz {100 * c['success_rate']:.0f} %"
            for c in configs if c["success_rate"] < 1.0) + (f"; {failed} trials failed" if failed else "") + "."
    return ("; ".join(parts) + ". " if parts else "") + tail


def suite_summary(result: ComparisonResult) -> str:
    """One Markdown table of a comparison, one row per scenario (or motion), UKF setting and imaging rate: the
    reactive and predictive controllers' targeting error (mean ± std over the seeds, mm) and successes, the
    paired difference predictive − reactive (mean ± std, mm), the two floors of rule 2 where the comparison ran
    the oracle (``--floors``), and rule 2's verdict (see :func:`rule2`).  The headline of ``compare --suite``;
    :func:`format_markdown` has every figure."""
    paired = paired_differences(result.trials)
    lines = ["| scenario | UKF | imaging | reactive (mm) | success | predictive (mm) | success | "
             "predictive − reactive (mm) | floor: oracle / perception (mm) | rule 2 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for sc, motion in sorted({(c.get("scenario", ""), c["motion"]) for c in result.configurations}):
        configs = [c for c in result.configurations if (c.get("scenario", ""), c["motion"]) == (sc, motion)]
        by = {(c["controller"], c["ukf"], c["rate_hz"]): c for c in configs}
        checks = {(c["ukf"], c["rate_hz"]): c for c in rule2(configs, {k: v for k, v in paired.items()
                                                                      if k[:2] == (sc, motion)})}
        for (u, r) in sorted({(c["ukf"], c["rate_hz"]) for c in configs if c["controller"] != "oracle"},
                             key=lambda k: (not k[0], -k[1])):
            cells = []
            for who in ("reactive", "predictive"):
                c = by.get((who, u, r))
                cells += ["–", "–"] if c is None else [
                    f"{c['targeting_error_mm']['mean']:.2f} ± {c['targeting_error_mm']['std']:.2f}",
                    f"{round(c['success_rate'] * c['seeds'])}/{c['seeds']}"]
            d = paired.get((sc, motion, u, r))
            cells.append("–" if d is None or len(d) < 2 else f"{np.mean(d):+.2f} ± {np.std(d, ddof=1):.2f}")
            check = checks.get((u, r))
            if check is None:
                cells += ["–", "–"]
            else:
                perception = check["perception_floor_mm"]
                cells.append(f"{check['oracle_mm']:.2f} / " + ("–" if perception is None else f"{perception:.2f}"))
                cells.append(("met" if check["passed"] else "not met") + (
                    f" (non-inferior: {check['difference_mm']:+.2f} ≤ {check['allowed_mm']:.2f})"
                    if check["test"] == "non-inferior" else
                    f" (closes {100 * check['gap_closed']:.0f} % of the gap, ≥ {100 * RULE2_GAP_CLOSED:.0f} %)"))
            lines.append(f"| {sc or motion} | {'on' if u else 'off'} | {r:g} Hz | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_markdown(result: ComparisonResult) -> str:
    """The comparison as Markdown: per scenario (or per motion), the configurations' table, the paired
    differences and a verdict paragraph written from them."""
    paired = paired_differences(result.trials)
    groups = sorted({(c.get("scenario", ""), c["motion"]) for c in result.configurations})
    lines: list[str] = []
    for sc, motion in groups:
        configs = [c for c in result.configurations if (c.get("scenario", ""), c["motion"]) == (sc, motion)]
        mine = {k: v for k, v in paired.items() if k[:2] == (sc, motion)}
        if sc:
            lines += [f"### {sc} ({motion} motion)", ""]
        elif len(groups) > 1:
            lines += [f"### {motion} motion", ""]
        lines += _table(configs)
        if mine:
            lines += [""] + _paired_table(mine)
        lines += ["", "Verdict: " + verdict(configs, mine), ""]
    seeds = result.configurations[0]["seeds"] if result.configurations else 0
    settings = result.settings
    scenarios = settings.get("suite") or [settings.get("base", {})]
    plants = sorted({sc.get("phantom", {}).get("plant", {}).get("name", "ideal") for sc in scenarios})
    trackers = sorted({sc.get("tracker_kind", "points") for sc in scenarios})
    first = settings.get("first_seed", 0)
    lines.append(f"Plant: {', '.join(plants)} (docs/guide/plant-effects.md); tracker: {', '.join(trackers)}. "
                 f"{seeds} seeds per configuration ({first}–{first + seeds - 1}); targeting error = transversal "
                 "distance true tip – target at the target depth; success = depth reached with an error below 1 mm, no "
                 "period inside the obstacle's clearance and the phantom's stretch within its bound; "
                 "stretch measured on the phantom; peaks are the largest over axes and trials of peak / limit "
                 "(ruckig output).")
    if result.failed_trials:
        lines.append(f"{len(result.failed_trials)} trials failed: " +
                     "; ".join(f"{r.get('scenario') or r['motion']} {r['controller']} seed {r['seed']}: {r['error']}"
                               for r in result.failed_trials))
    return "\n".join(lines)
