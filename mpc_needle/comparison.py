"""The controller comparison (``mpc-needle compare``): reactive vs predictive, UKF on/off, 30/1 Hz, per motion.

Every configuration runs the same seeds (same phantoms, same camera noise), so
the table compares controllers on identical trials.  Trials run in a local
process pool; the numbers do not depend on the number of workers.
"""

from __future__ import annotations

import itertools
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import ParameterError
from .motion_profiles import PROFILES
from .provenance import provenance, to_jsonable
from .targeting import CONTROLLERS, TargetingSettings, run_targeting

#: Success: targeting error below this, m.
SUCCESS_M = 1e-3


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
        for m in self.motions:
            if m not in PROFILES:
                raise ParameterError("motions", m, " | ".join(PROFILES), "compare")

    def trials(self) -> list[TargetingSettings]:
        """Every trial's settings, in a fixed order."""
        return [replace(self.base, controller=c, ukf=u, rate_hz=r, motion=m, seed=sd)
                for m, c, u, r, sd in itertools.product(self.motions, self.controllers, self.ukf, self.rates_hz,
                                                        range(self.seeds))]


def _run(settings: TargetingSettings) -> dict:
    return run_targeting(settings).summary()


def run_comparison(settings: ComparisonSettings | None = None) -> dict:
    """Run every trial and aggregate per configuration.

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
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            rows = list(pool.map(_run, trials, chunksize=1))
    else:
        rows = [_run(t) for t in trials]
    configs = []
    for key, group in itertools.groupby(rows, key=lambda r: (r["motion"], r["controller"], r["ukf"], r["rate_hz"])):
        g = list(group)
        err = np.array([r["targeting_error_mm"] for r in g])
        stretch = np.array([r["max_tissue_stretch_mm"] for r in g])
        ms_med = np.array([r["controller_ms"]["median"] for r in g])
        ms_p95 = np.array([r["controller_ms"]["p95"] for r in g])
        tip_err = np.array([r["model_tip_error_mm"][0] for r in g])
        statuses: dict = {}
        for r in g:
            for k, v in r["qp_status_counts"].items():
                statuses[k] = statuses.get(k, 0) + v
        configs.append({
            "motion": key[0], "controller": key[1], "ukf": key[2], "rate_hz": key[3], "seeds": len(g),
            "targeting_error_mm": {"mean": float(err.mean()), "std": float(err.std()), "median": float(np.median(err)),
                                   "max": float(err.max())},
            "success_rate": float(np.mean(err < SUCCESS_M * 1e3)),
            "reached_depth": int(sum(r["end_reason"] == "target depth reached" for r in g)),
            "max_tissue_stretch_mm": {"mean": float(stretch.mean()), "max": float(stretch.max())},
            "base_path_length_mm": float(np.mean([r["base_path_length_mm"] for r in g])),
            "peak_velocity": np.max([r["peak_velocity"] for r in g], axis=0).tolist(),
            "peak_acceleration": np.max([r["peak_acceleration"] for r in g], axis=0).tolist(),
            "peak_jerk": np.max([r["peak_jerk"] for r in g], axis=0).tolist(),
            "limits_respected": bool(all(r["limits_respected"] for r in g)),
            "model_tip_error_mm": float(tip_err.mean()),
            "controller_ms": {"median": float(np.median(ms_med)), "p95": float(np.max(ms_p95))},
            "qp_status_counts": statuses,
        })
    return {"configurations": configs, "trials": rows, "settings": to_jsonable(s), "provenance": provenance()}


def format_markdown(result: dict) -> str:
    """The comparison table as Markdown (one row per configuration)."""
    lines = ["| motion | controller | UKF | imaging | error (mm) mean ± std | max | success < 1 mm | "
             "max stretch (mm) | base path (mm) | limits | model tip error (mm) | controller ms median / p95 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["configurations"]:
        e = c["targeting_error_mm"]
        lines.append(
            f"| {c['motion']} | {c['controller']} | {'on' if c['ukf'] else 'off'} | {c['rate_hz']:g} Hz | "
            f"{e['mean']:.2f} ± {e['std']:.2f} | {e['max']:.2f} | {100 * c['success_rate']:.0f} % | "
            f"{c['max_tissue_stretch_mm']['mean']:.2f} (max {c['max_tissue_stretch_mm']['max']:.2f}) | "
            f"{c['base_path_length_mm']:.1f} | {'ok' if c['limits_respected'] else 'EXCEEDED'} | "
            f"{c['model_tip_error_mm']:.2f} | {c['controller_ms']['median']:.2f} / {c['controller_ms']['p95']:.2f} |")
    seeds = result["configurations"][0]["seeds"] if result["configurations"] else 0
    lines.append("")
    lines.append(f"{seeds} seeds per configuration; targeting error = transversal distance true tip – target at "
                 "the target depth; stretch measured on the phantom.")
    return "\n".join(lines)


def save_comparison(result: dict, out_dir: str | Path) -> list[Path]:
    """Write ``compare.md`` and ``compare.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "compare.md", out / "compare.json"
    md.write_text(format_markdown(result) + "\n")
    js.write_text(json.dumps(result, indent=1, allow_nan=False, default=to_jsonable))
    return [md, js]
