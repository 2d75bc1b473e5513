"""The controller comparison (``mpc-needle compare``): reactive vs predictive, UKF on/off, 30/1 Hz, per motion.

Every configuration runs the same seeds (same phantoms, same camera noise), so
the table compares controllers on identical trials.  Trials run in a local
process pool; the numbers do not depend on the number of workers.
"""

from __future__ import annotations

import itertools
import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import ParameterError
from .motion_profiles import PROFILES
from .progress import progress
from .provenance import provenance, to_jsonable
from .targeting import CONTROLLERS, TargetingSettings, run_targeting

@dataclass(frozen=True)
class ComparisonSettings:
    """What ``compare`` runs.

    Attributes
    ----------
    seeds : int
        Seeds 0 .. seeds-1 per configuration.
    motions, controllers : tuple of str
    ukf : tuple of bool
    rates_hz : tuple of float
    workers : int
        Processes of the local pool (1 runs in this process).
    base : TargetingSettings
        Everything else.
    """

    seeds: int = 2
    motions: tuple[str, ...] = PROFILES
    controllers: tuple[str, ...] = CONTROLLERS
    ukf: tuple[bool, ...] = (True, False)
    rates_hz: tuple[float, ...] = (30.0, 1.0)
    workers: int = 2
    base: TargetingSettings = TargetingSettings()

    def __post_init__(self) -> None:
        if not (isinstance(self.seeds, int) and 1 <= self.seeds <= 10_000):
            raise ParameterError("seeds", self.seeds, "integer 1 <= N <= 10000", "compare")
        if not (isinstance(self.workers, int) and 1 <= self.workers <= 256):
            raise ParameterError("workers", self.workers, "integer 1 <= N <= 256", "compare")
        for name, values in (("motions", self.motions), ("controllers", self.controllers), ("ukf", self.ukf),
                             ("rates_hz", self.rates_hz)):
            if not values:
                raise ParameterError(name, list(values), "at least one value", "compare")
        for m in self.motions:
            if m not in PROFILES:
                raise ParameterError("motions", m, " | ".join(PROFILES), "compare")
        for c in self.controllers:
            if c not in CONTROLLERS:
                raise ParameterError("controllers", c, " | ".join(CONTROLLERS), "compare")

    def trials(self) -> list[TargetingSettings]:
        """Every trial's settings, in a fixed order."""
        return [replace(self.base, controller=c, ukf=u, rate_hz=r, motion=m, seed=sd)
                for m, c, u, r, sd in itertools.product(self.motions, self.controllers, self.ukf, self.rates_hz,
                                                        range(self.seeds))]


#: Series kept from each configuration's first seed, for the Fig. 5 overlay.
_FIG5_SERIES = ("depth_m", "axis_distance_model_m", "axis_distance_measured_m")


def _run(settings: TargetingSettings) -> dict:
    """One trial; an exception is recorded with the trial's settings, the comparison goes on."""
    try:
        r = run_targeting(settings)
    except Exception as exc:  # noqa: BLE001 - any failure of one trial is data, not a crash
        return {"controller": settings.controller, "ukf": settings.ukf, "rate_hz": settings.rate_hz,
                "motion": settings.motion, "seed": settings.seed, "error": f"{type(exc).__name__}: {exc}"}
    out = r.summary()
    out["step_ms"] = r.series["controller_ms"][:-1]
    if settings.seed == 0:
        out["series"] = {k: r.series[k] for k in _FIG5_SERIES}
    return out


def run_comparison(settings: ComparisonSettings | None = None, quiet: bool = False) -> dict:
    """Run every trial and aggregate per configuration (``quiet``: no progress bar).

    Returns
    -------
    dict
        ``{"configurations": [{"controller", "ukf", "rate_hz", "motion", "targeting_error_mm": {"mean", "std",
        "max"}, "success_rate", "max_tissue_stretch_mm": {"mean", "max"}, ...}], "trials": [...],
        "settings": ..., "provenance": ...}``.
    """
    s = settings or ComparisonSettings()
    trials = s.trials()
    workers = min(s.workers, os.cpu_count() or 1, len(trials))

    rows: list = [None] * len(trials)
    with progress(len(trials), quiet, "compare") as bar:
        def done(i: int, row: dict) -> None:
            rows[i] = row
            bar.update(1)
            bar.set_postfix(failed=sum(1 for r in rows if r is not None and "error" in r))

        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(_run, t): i for i, t in enumerate(trials)}
                for f in as_completed(futures):
                    done(futures[f], f.result())
        else:
            for i, t in enumerate(trials):
                done(i, _run(t))
    configs = []
    failed = [r for r in rows if "error" in r]
    for key, group in itertools.groupby(rows, key=lambda r: (r["motion"], r["controller"], r["ukf"], r["rate_hz"])):
        g = [r for r in group if "error" not in r]
        if not g:
            continue
        err = np.array([r["targeting_error_mm"] for r in g])
        stretch = np.array([r["max_tissue_stretch_mm"] for r in g])
        steps_ms = np.concatenate([r.pop("step_ms") for r in g])
        tip_err = np.array([r["model_tip_error_mm"][0] for r in g])
        statuses: dict = {}
        for r in g:
            for k, v in r["qp_status_counts"].items():
                statuses[k] = statuses.get(k, 0) + v
        configs.append({
            "motion": key[0], "controller": key[1], "ukf": key[2], "rate_hz": key[3], "seeds": len(g),
            "targeting_error_mm": {"mean": float(err.mean()), "std": float(err.std()), "median": float(np.median(err)),
                                   "max": float(err.max())},
            "success_rate": float(np.mean([r["reached"] for r in g])),
            "failed_trials": sum(1 for r in failed if (r["motion"], r["controller"], r["ukf"], r["rate_hz"]) == key),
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
            "peak_fraction_of_limit": _peak_fractions(g, s.base.robot),
            "qp_status_counts": statuses,
        })
    series = {(r["motion"], r["controller"], r["ukf"], r["rate_hz"]): r.pop("series") for r in rows if "series" in r}
    for r in rows:
        r.pop("step_ms", None)
    return {"configurations": configs, "trials": rows, "failed_trials": failed, "settings": to_jsonable(s), "provenance": provenance(),
            "series": series}


def _peak_fractions(rows: list[dict], robot: str) -> dict:
    """Largest peak velocity, acceleration and jerk over the trials, as fractions of the limits (max over axes)."""
    from .robot import load_robot

    p = load_robot(robot)
    out = {}
    for key, lim in (("velocity", p.max_velocity), ("acceleration", p.max_acceleration), ("jerk", p.max_jerk)):
        peak = np.max([r[f"peak_{key}"] for r in rows], axis=0)
        out[key] = float(np.max(peak / np.array(lim)))
    return out


def format_markdown(result: dict) -> str:
    """The comparison table as Markdown (one row per configuration)."""
    lines = ["| motion | controller | UKF | imaging | error (mm) mean ± std | median | max | success < 1 mm | "
             "max stretch (mm) | base path (mm) | peak v / a / j (of limit) | model tip error (mm) | "
             "controller ms median / p95 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["configurations"]:
        e = c["targeting_error_mm"]
        lines.append(
            f"| {c['motion']} | {c['controller']} | {'on' if c['ukf'] else 'off'} | {c['rate_hz']:g} Hz | "
            f"{e['mean']:.2f} ± {e['std']:.2f} | {e['median']:.2f} | {e['max']:.2f} | {100 * c['success_rate']:.0f} % | "
            f"{c['max_tissue_stretch_mm']['mean']:.2f} (max {c['max_tissue_stretch_mm']['max']:.2f}) | "
            f"{c['base_path_length_mm']:.1f} | {c['peak_fraction_of_limit']['velocity']:.2f} / "
            f"{c['peak_fraction_of_limit']['acceleration']:.2f} / {c['peak_fraction_of_limit']['jerk']:.2f}"
            f"{'' if c['limits_respected'] else ' EXCEEDED'} | "
            f"{c['model_tip_error_mm']:.2f} | {c['controller_ms']['median']:.2f} / {c['controller_ms']['p95']:.2f} |")
    seeds = result["configurations"][0]["seeds"] if result["configurations"] else 0
    lines.append("")
    lines.append(f"{seeds} seeds per configuration; targeting error = transversal distance true tip – target at "
                 "the target depth; success = depth reached with an error below 1 mm; stretch measured on the "
                 "phantom; peaks are the largest over axes and trials of peak / limit (ruckig output).")
    if result.get("failed_trials"):
        lines.append(f"{len(result['failed_trials'])} trials failed: " +
                     "; ".join(f"{r['controller']} {r['motion']} seed {r['seed']}: {r['error']}"
                               for r in result["failed_trials"]))
    return "\n".join(lines)


def plot_fig5(result: dict, motion: str, ax=None):
    """Paper Fig. 5 per configuration (seed 0): model tip-axis distance to the target versus depth.

    ``ax``: one matplotlib axes or None.  Returns the figure.
    """
    from matplotlib.figure import Figure

    if ax is None:
        fig = Figure(figsize=(8.0, 4.5), layout="constrained")
        ax = fig.subplots()
    fig = ax.figure
    for i, ((m, c, u, r), ser) in enumerate(sorted(result["series"].items())):
        if m != motion:
            continue
        label = f"{c}, UKF {'on' if u else 'off'}, {r:g} Hz"
        line, = ax.plot(ser["depth_m"] * 1e3, ser["axis_distance_model_m"] * 1e3, lw=1.2, label=f"{label} (model)")
        ax.plot(ser["depth_m"] * 1e3, ser["axis_distance_measured_m"] * 1e3, lw=0.4, alpha=0.35,
                color=line.get_color())
    ax.set_xlabel("tip depth (mm)")
    ax.set_ylabel("distance tip axis – target (mm)")
    ax.set_ylim(0.0, 10.0)
    ax.set_title(f"transversal distance to the target, {motion} motion, seed 0 (thin: measured)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="x-small", ncol=2)
    return fig


def save_comparison(result: dict, out_dir: str | Path) -> list[Path]:
    """Write ``compare.md``, ``compare.json`` and ``fig5_<motion>.png`` per motion."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "compare.md", out / "compare.json"
    md.write_text(format_markdown(result) + "\n")
    doc = {k: v for k, v in result.items() if k != "series"}
    js.write_text(json.dumps(doc, indent=1, allow_nan=False, default=to_jsonable))
    written = [md, js]
    for motion in sorted({key[0] for key in result.get("series", {})}):
        p = out / f"fig5_{motion}.png"
        plot_fig5(result, motion).savefig(p, dpi=110)
        written.append(p)
    return written
