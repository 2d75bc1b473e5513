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
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import ParameterError, check_choice, check_range
from ..io.archive import from_dict, read_json, save_figure, write_json
from ..io.provenance import provenance, to_jsonable
from ..model.robot_params import load_robot
from ..sim.motion_profiles import PROFILES
from ..sim.phantom import PhantomSettings
from ..sim.plant_settings import PLANT_PRESETS
from .progress import progress
from .sweep import TrialRecord, run_trials
from .sweep_spec import Trial
from .targeting_settings import CONTROLLERS, TargetingSettings

__all__ = ["ComparisonSettings", "ComparisonResult", "run_comparison", "format_markdown", "paired_differences",
           "FIG5_SERIES"]

#: Series kept from every trial, for Fig. 5 (one panel per configuration, a curve pair per seed).
FIG5_SERIES = ("depth_m", "axis_distance_model_m", "axis_distance_measured_m")


@dataclass(frozen=True)
class ComparisonSettings:
    """What ``compare`` runs.

    Attributes
    ----------
    seeds : int
        Seeds per configuration: ``first_seed`` .. ``first_seed + seeds - 1``.
    first_seed : int
        The first of them (default 0; report on seeds not used for tuning by starting elsewhere).
    motions, controllers : tuple of str
    ukf : tuple of bool
    rates_hz : tuple of float
    workers : int
        Processes of the local pool (1 runs in this process).
    base : TargetingSettings
        Everything else; by default in the ``realistic`` plant (:mod:`mpc_needle.sim.plant_settings`).
    """

    seeds: int = 2
    first_seed: int = 0
    motions: tuple[str, ...] = PROFILES
    controllers: tuple[str, ...] = CONTROLLERS
    ukf: tuple[bool, ...] = (True, False)
    rates_hz: tuple[float, ...] = (30.0, 1.0)
    workers: int = 2
    base: TargetingSettings = TargetingSettings(phantom=PhantomSettings(plant=PLANT_PRESETS["realistic"]))

    def __post_init__(self) -> None:
        src = "compare"
        check_range("seeds", self.seeds, 1, 10_000, src, integer=True)
        check_range("first_seed", self.first_seed, 0, 2**31 - 1, src, integer=True)
        check_range("workers", self.workers, 1, 256, src, integer=True)
        for name, values in (("motions", self.motions), ("controllers", self.controllers), ("ukf", self.ukf),
                             ("rates_hz", self.rates_hz)):
            if not values:
                raise ParameterError(name, list(values), "at least one value", src)
        for m in self.motions:
            check_choice("motions", m, PROFILES, src)
        for c in self.controllers:
            check_choice("controllers", c, CONTROLLERS, src)

    def trials(self) -> list[TargetingSettings]:
        """Every trial's settings, in a fixed order."""
        return [replace(self.base, controller=c, ukf=u, rate_hz=r, motion=m, seed=sd)
                for m, c, u, r, sd in itertools.product(self.motions, self.controllers, self.ukf, self.rates_hz,
                                                        range(self.first_seed, self.first_seed + self.seeds))]


def _trial(settings: TargetingSettings) -> Trial:
    point = (("motion", settings.motion), ("controller", settings.controller), ("ukf", settings.ukf),
             ("rate_hz", settings.rate_hz))
    return Trial.of(settings, point, ("controller_ms", *FIG5_SERIES))


def _row(rec: TrialRecord) -> dict:
    """A trial of ``compare.json``: the run's summary, or its grid keys, seed and error."""
    if rec.status != "ok":
        return {k: rec.keys[k] for k in ("controller", "ukf", "rate_hz", "motion", "seed")} | {"error": rec.error}
    return dict(rec.summary)


def _configuration(key: tuple, g: list[dict], steps_ms: np.ndarray, failed: int, robot: str) -> dict:
    err = np.array([r["targeting_error_mm"] for r in g])
    stretch = np.array([r["max_tissue_stretch_mm"] for r in g])
    tip_err = np.array([r["model_tip_error_mm"][0] for r in g])
    statuses: dict = {}
    for r in g:
        for k, v in r["qp_status_counts"].items():
            statuses[k] = statuses.get(k, 0) + v
    return {
        "motion": key[0], "controller": key[1], "ukf": key[2], "rate_hz": key[3], "seeds": len(g),
        "targeting_error_mm": {"mean": float(err.mean()), "std": float(err.std()), "median": float(np.median(err)),
                               "max": float(err.max())},
        "success_rate": float(np.mean([r["reached"] for r in g])),
        "failed_trials": failed,
        "reached_depth": int(sum(r["end_reason"] == "target depth reached" for r in g)),
        "max_tissue_stretch_mm": {"mean": float(stretch.mean()), "max": float(stretch.max())},
        "base_path_length_mm": float(np.mean([r["base_path_length_mm"] for r in g])),
        "peak_velocity": np.max([r["peak_velocity"] for r in g], axis=0).tolist(),
        "peak_acceleration": np.max([r["peak_acceleration"] for r in g], axis=0).tolist(),
        "peak_jerk": np.max([r["peak_jerk"] for r in g], axis=0).tolist(),
        "limits_respected": bool(all(r["limits_respected"] for r in g)),
        "model_tip_error_mm": float(tip_err.mean()),
        "controller_ms": {"median": float(np.median(steps_ms)), "p95": float(np.percentile(steps_ms, 95))},
        "clipped_commands": int(sum(r["clipped_commands"] for r in g)),
        "ruckig_errors": int(sum(r["ruckig_errors"] for r in g)),
        "peak_fraction_of_limit": _peak_fractions(g, robot),
        "qp_status_counts": statuses,
    }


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
        Per (motion, controller, UKF, rate): targeting error (mean, std, median, max, mm), success rate,
        stretch, base path, peaks, model tip error, controller step time (median, p95 over all steps, ms),
        QP statuses (see :func:`format_markdown`).
    trials : list of dict
        Every trial's summary (or its error), in trial order.
    failed_trials : list of dict
    settings : dict
        The :class:`ComparisonSettings`, JSON-ready.
    provenance : dict
    series : dict
        ``(motion, controller, ukf, rate_hz, seed) -> {series}`` of every finished trial, for Fig. 5.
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
            key = f"{t['motion']} {t['controller'][:4]} {'ukf' if t['ukf'] else 'no-ukf'} {t['rate_hz']:g}Hz"
            groups.setdefault(key, []).append(t["targeting_error_mm"])
        return groups

    def plot(self, ax=None, motion: str | None = None):
        """Paper Fig. 5 of one motion (default the first) as small multiples, one panel per configuration with
        every seed (:func:`~mpc_needle.plotting.comparison.plot_fig5`), or with ``motion="errors"`` a box plot
        of the targeting errors.  ``ax``: the axes (one per configuration; one for the box plot) or None;
        returns the figure."""
        if motion == "errors":
            from ..plotting.distributions import plot_error_distribution

            return plot_error_distribution(self.errors_by_configuration(), ax=ax)
        from ..plotting.comparison import plot_fig5

        motions = sorted({key[0] for key in self.series})
        return plot_fig5(self, motion or (motions[0] if motions else "manual"), ax=ax)

    def save(self, out_dir: str | Path, figures: bool = True) -> list[Path]:
        """Write ``compare.md``, ``compare.json`` (with the Fig. 5 series) and ``fig5_<motion>.png`` per motion."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        md = out / "compare.md"
        md.write_text(format_markdown(self) + "\n")
        doc = {"configurations": self.configurations, "trials": self.trials, "failed_trials": self.failed_trials,
               "settings": self.settings, "provenance": self.provenance,
               "fig5_series": [{"key": list(k), **s} for k, s in sorted(self.series.items())]}
        written = [md, write_json(out / "compare.json", doc)]
        if figures:
            written += [save_figure(self.plot(motion=motion), out / f"fig5_{motion}.png")
                        for motion in sorted({key[0] for key in self.series})]
        return written

    @classmethod
    def load(cls, directory: str | Path) -> "ComparisonResult":
        """Read ``compare.json`` written by :meth:`save`."""
        doc = read_json(Path(directory) / "compare.json")
        series = {tuple(s["key"]): {k: np.asarray(v) for k, v in s.items() if k != "key"}
                  for s in doc.get("fig5_series", [])}
        return cls(doc["configurations"], doc["trials"], doc["failed_trials"], doc["settings"], doc["provenance"],
                   series)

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
    for key, group in itertools.groupby(zip(rows, records),
                                        key=lambda rr: (rr[0]["motion"], rr[0]["controller"], rr[0]["ukf"],
                                                        rr[0]["rate_hz"])):
        pairs = [(row, rec) for row, rec in group if rec.status == "ok"]
        if not pairs:
            continue
        steps_ms = np.concatenate([rec.series["controller_ms"][:-1] for _, rec in pairs])
        n_failed = sum(1 for r in failed if (r["motion"], r["controller"], r["ukf"], r["rate_hz"]) == key)
        configs.append(_configuration(key, [row for row, _ in pairs], steps_ms, n_failed, s.base.robot))
    series = {(r["motion"], r["controller"], r["ukf"], r["rate_hz"], r["seed"]): {k: rec.series[k] for k in FIG5_SERIES}
              for r, rec in zip(rows, records) if rec.status == "ok" and all(k in rec.series for k in FIG5_SERIES)}
    return ComparisonResult(configs, rows, failed, to_jsonable(s), provenance(), series)


def paired_differences(trials: list[dict]) -> dict[tuple, np.ndarray]:
    """Predictive minus reactive targeting error (mm) per (motion, UKF, rate), over the seeds both finished."""
    errs: dict = {}
    for t in trials:
        if "error" not in t:
            errs[(t["motion"], t["ukf"], t["rate_hz"], t["controller"], t["seed"])] = t["targeting_error_mm"]
    out: dict = {}
    for (m, u, r, c, sd), e in errs.items():
        other = errs.get((m, u, r, "reactive", sd))
        if c == "predictive" and other is not None:
            out.setdefault((m, u, r), []).append(e - other)
    return {k: np.array(v) for k, v in out.items()}


def format_markdown(result: ComparisonResult) -> str:
    """The comparison table as Markdown (one row per configuration)."""
    lines = ["| motion | controller | UKF | imaging | error (mm) mean ± std | median | max | success < 1 mm | "
             "max stretch (mm) | base path (mm) | peak v / a / j (of limit) | model tip error (mm) | "
             "controller ms median / p95 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in result.configurations:
        e = c["targeting_error_mm"]
        lines.append(
            f"| {c['motion']} | {c['controller']} | {'on' if c['ukf'] else 'off'} | {c['rate_hz']:g} Hz | "
            f"{e['mean']:.2f} ± {e['std']:.2f} | {e['median']:.2f} | {e['max']:.2f} | "
            f"{100 * c['success_rate']:.0f} % | "
            f"{c['max_tissue_stretch_mm']['mean']:.2f} (max {c['max_tissue_stretch_mm']['max']:.2f}) | "
            f"{c['base_path_length_mm']:.1f} | {c['peak_fraction_of_limit']['velocity']:.2f} / "
            f"{c['peak_fraction_of_limit']['acceleration']:.2f} / {c['peak_fraction_of_limit']['jerk']:.2f}"
            f"{'' if c['limits_respected'] else ' EXCEEDED'} | "
            f"{c['model_tip_error_mm']:.2f} | {c['controller_ms']['median']:.2f} / {c['controller_ms']['p95']:.2f} |")
    seeds = result.configurations[0]["seeds"] if result.configurations else 0
    lines.append("")
    plant = result.settings.get("base", {}).get("phantom", {}).get("plant", {}).get("name", "ideal")
    lines.append(f"Plant: {plant} (docs/plant.md). "
                 f"{seeds} seeds per configuration; targeting error = transversal distance true tip – target at "
                 "the target depth; success = depth reached with an error below 1 mm; stretch measured on the "
                 "phantom; peaks are the largest over axes and trials of peak / limit (ruckig output).")
    paired = paired_differences(result.trials)
    if paired:
        lines += ["", "Paired difference predictive − reactive over the same seeds (negative: predictive closer):",
                  "", "| motion | UKF | imaging | seeds | error difference (mm) mean ± std | predictive better |",
                  "|---|---|---|---|---|---|"]
        for (m, u, r), d in paired.items():
            lines.append(f"| {m} | {'on' if u else 'off'} | {r:g} Hz | {len(d)} | "
                         f"{np.mean(d):+.2f} ± {np.std(d):.2f} | {int(np.sum(d < 0))} of {len(d)} |")
    if result.failed_trials:
        lines.append(f"{len(result.failed_trials)} trials failed: " +
                     "; ".join(f"{r['controller']} {r['motion']} seed {r['seed']}: {r['error']}"
                               for r in result.failed_trials))
    return "\n".join(lines)
