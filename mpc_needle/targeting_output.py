"""Saving targeting runs: time series (.npz), summary and settings (JSON), figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .provenance import provenance, to_jsonable
from .targeting import TargetingResult


def run_name(result: TargetingResult) -> str:
    """File stem of a run: ``target-<controller>-<ukf|noukf>-<rate>hz-<motion>-seed<S>``."""
    s = result.settings
    return f"target-{s.controller}-{'ukf' if s.ukf else 'noukf'}-{s.rate_hz:g}hz-{s.motion}-seed{s.seed}"


def save_targeting(result: TargetingResult, out_dir: str | Path, figures: bool = True) -> list[Path]:
    """Write ``<name>.npz`` (time series), ``<name>.json`` (summary, settings, provenance) and, with
    ``figures``, ``<name>-fig5.png``, ``<name>-paths.png`` and ``<name>-velocity.png``.  Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = run_name(result)
    written = []
    p = out / f"{name}.npz"
    statuses = np.array(result.qp_status, dtype=str)  # as wide as the longest status
    np.savez_compressed(p, target_m=result.target_m, qp_status=statuses, **result.series)
    written.append(p)
    doc = {"summary": result.summary(), "settings": result.settings.to_dict(), "motion": result.motion,
           "provenance": provenance()}
    p = out / f"{name}.json"
    p.write_text(json.dumps(doc, indent=1, allow_nan=False, default=to_jsonable))
    written.append(p)
    if figures:
        from .targeting_plots import plot_axis_distance, plot_paths, plot_robot_velocity

        for suffix, fig in (("fig5", plot_axis_distance([result])), ("paths", plot_paths(result)),
                            ("velocity", plot_robot_velocity(result))):
            p = out / f"{name}-{suffix}.png"
            fig.savefig(p, dpi=110)
            written.append(p)
    return written
