"""``mpc-needle report DIR``: a Markdown report from saved results, without rerunning anything.

It recognises, in ``DIR``:

* ``track.json`` (from ``track --out``): Table II and the Fig. 3/4 images;
* ``target-*.json`` (from ``target --out``): one row per run and its figures;
* ``compare.json`` (from ``compare --out``): the comparison table, a box plot
  of the targeting error per configuration and the Fig. 5 images;
* ``results.csv`` (from ``sweep --out``): the sweep summary and a box plot of
  the targeting error per grid point.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .errors import ParameterError


def plot_error_distribution(groups: Mapping[str, Sequence[float]], ax: Axes | None = None,
                            title: str = "targeting error per configuration") -> Figure:
    """Box plot (with the points) of targeting errors, mm, one box per labelled group."""
    if ax is None:
        fig = Figure(figsize=(max(6.0, 0.6 * len(groups) + 2.0), 4.5), layout="constrained")
        ax = fig.subplots()
    fig = ax.figure
    labels = list(groups)
    data = [np.asarray(groups[k], float) for k in labels]
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels)
    rng = np.random.default_rng(0)  # jitter only
    for i, d in enumerate(data, start=1):
        ax.plot(i + rng.uniform(-0.12, 0.12, len(d)), d, ".", color="tab:blue", ms=3, alpha=0.6)
    ax.axhline(1.0, color="tab:red", ls="--", lw=0.8, label="1 mm (success)")
    ax.set_ylabel("targeting error (mm)")
    ax.set_xlabel("configuration")
    ax.set_title(title)
    ax.tick_params(axis="x", labelrotation=60, labelsize="x-small")
    ax.legend(fontsize="x-small")
    return fig


def _track_section(d: Path) -> list[str]:
    from .tracking_output import format_table

    doc = json.loads((d / "track.json").read_text())
    rates = tuple(doc["settings"]["rates_hz"])
    lines = ["## Tracking experiment (Table II)", "",
             f"Seeds {doc['seeds']}, motion `{doc['summary']['motion']}`, UKF `{doc['summary']['motion_model']}`.",
             "", "```", format_table(doc["summary"], rates), "```", ""]
    for img in sorted(d.glob("fig3_*.png")) + sorted(d.glob("fig4_*.png")):
        lines += [f"![{img.stem}]({img.name})", ""]
    return lines


def _target_section(d: Path, files: list[Path]) -> list[str]:
    lines = ["## Targeting runs", "", "| run | error (mm) | reached | max stretch (mm) | limits | controller ms |",
             "|---|---|---|---|---|---|"]
    for f in files:
        s = json.loads(f.read_text())["summary"]
        lines.append(f"| {f.stem} | {s['targeting_error_mm']:.3f} | {s['reached']} | {s['max_tissue_stretch_mm']:.2f} "
                     f"| {'ok' if s['limits_respected'] else 'EXCEEDED'} | {s['controller_ms']['median']:.2f} |")
    lines.append("")
    for f in files:
        for suffix in ("fig5", "paths", "velocity"):
            img = d / f"{f.stem}-{suffix}.png"
            if img.exists():
                lines += [f"![{img.stem}]({img.name})", ""]
    return lines


def _compare_section(d: Path, written: list[Path]) -> list[str]:
    from .comparison import format_markdown

    doc = json.loads((d / "compare.json").read_text())
    lines = ["## Controller comparison", "", format_markdown(doc), ""]
    groups: dict = {}
    for t in doc["trials"]:
        if "error" in t:
            continue
        key = f"{t['motion']} {t['controller'][:4]} {'ukf' if t['ukf'] else 'no-ukf'} {t['rate_hz']:g}Hz"
        groups.setdefault(key, []).append(t["targeting_error_mm"])
    if groups:
        p = d / "report_compare_errors.png"
        plot_error_distribution(groups).savefig(p, dpi=110)
        written.append(p)
        lines += [f"![targeting error per configuration]({p.name})", ""]
    for img in sorted(d.glob("fig5_*.png")):
        lines += [f"![{img.stem}]({img.name})", ""]
    return lines


def _sweep_section(d: Path, written: list[Path]) -> list[str]:
    from .sweep import GRID_KEYS, format_summary, read_results, summarise_rows

    rows = read_results(d)
    lines = ["## Sweep", "", format_summary(summarise_rows(rows)), ""]
    groups: dict = {}
    for r in rows:
        if r["status"] != "ok":
            continue
        key = " ".join(str(r[k]) for k in GRID_KEYS if r[k] not in ("", None))
        groups.setdefault(key, []).append(r["targeting_error_mm"])
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += [f"{len(failed)} failed trials: " + "; ".join(f"{r['trial_id']} (seed {r['seed']}): {r['error']}"
                                                               for r in failed), ""]
    if groups:
        p = d / "report_sweep_errors.png"
        plot_error_distribution(groups, title="targeting error per grid point").savefig(p, dpi=110)
        written.append(p)
        lines += [f"![targeting error per grid point]({p.name})", ""]
    return lines


def make_report(directory: str | Path) -> list[Path]:
    """Write ``report.md`` (and its box-plot figures) in ``directory`` from the results saved there.

    Returns the written paths.  Raises :class:`ParameterError` if nothing is recognised.
    """
    d = Path(directory)
    if not d.is_dir():
        raise ParameterError("DIR", str(d), "an existing results directory")
    written: list[Path] = []
    parts = [f"# mpc-needle report: {d.name}", ""]
    if (d / "track.json").exists():
        parts += _track_section(d)
    targets = sorted(d.glob("target-*.json"))
    if targets:
        parts += _target_section(d, targets)
    if (d / "compare.json").exists():
        parts += _compare_section(d, written)
    if (d / "results.csv").exists():
        parts += _sweep_section(d, written)
    if len(parts) == 2:
        raise ParameterError("DIR", str(d), "a directory with track.json, target-*.json, compare.json or results.csv")
    p = d / "report.md"
    p.write_text("\n".join(parts))
    return [p, *written]
