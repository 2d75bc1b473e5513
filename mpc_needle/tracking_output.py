"""Saving tracking results: time series (.npz), settings and summary (JSON), figures, and the text table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .provenance import provenance, to_jsonable
from .tracking import CASES, PAPER_TABLE_II, TrackingResult, rate_key, summarise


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
    return out


def save_tracking(results: list[TrackingResult], out_dir: str | Path, figures: bool = True) -> list[Path]:
    """Write ``track.json`` (pooled summary, settings, provenance), one ``track-seed<S>.npz`` per
    run and, for the first run, ``fig3_errors.png`` and ``fig4_cut_paths_<rate>hz.png``.

    Returns the written paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r in results:
        p = out / f"track-seed{r.settings.seed}.npz"
        np.savez_compressed(p, **series(r))
        written.append(p)
    doc = {"summary": summarise(results), "settings": results[0].settings.to_dict(), "provenance": provenance(),
           "seeds": [r.settings.seed for r in results]}
    p = out / "track.json"
    p.write_text(json.dumps(doc, indent=1, default=to_jsonable, allow_nan=False))
    written.append(p)
    if figures:
        from .tracking_plots import plot_cut_paths, plot_tracking_errors

        first = results[0]
        p = out / "fig3_errors.png"
        plot_tracking_errors(first).savefig(p, dpi=110)
        written.append(p)
        for rate in first.settings.rates_hz:
            p = out / f"fig4_cut_paths_{rate_key(rate)}hz.png"
            plot_cut_paths(first, rate).savefig(p, dpi=110)
            written.append(p)
    return written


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


def format_table(summary: dict, rates: tuple[float, ...]) -> str:
    """Table II of a summary: mean ± std (mm) per case and rate; the paper's means in brackets."""
    keys = [rate_key(r) for r in rates]
    width = 26
    head = f"{'':<44}" + "".join(f"{'position error, ' + k + ' Hz':<{width}}" for k in keys) + \
        "".join(f"{'1 cm prediction, ' + k + ' Hz':<{width}}" for k in keys)
    lines = [head]
    for case, name in CASES.items():
        row = f"{case} {name:<42}"
        for field, idx in (("position_error_mm", 0), ("prediction_error_mm", 1)):
            for k, r in zip(keys, rates):
                stats = summary["cases"][str(case)][k][field]
                m, s = stats if stats is not None else (math.nan, math.nan)
                ref = PAPER_TABLE_II[case].get(int(r)) if float(r).is_integer() else None
                paper = f" [{ref[idx][0]:.1f}]" if ref else ""
                row += f"{f'{m:.2f} ± {s:.2f}{paper}':<{width}}"
        lines.append(row)
    lines.append("mean ± std over all frames, mm; [paper Table II mean]")
    return "\n".join(lines)
