"""``mpc-needle report DIR``: a Markdown report from saved results, without rerunning anything.

Every result is read back with its class's ``load`` and reported from the
loaded object.  It recognises, in ``DIR``:

* ``track.json`` (from ``track --out``): Table II and the Fig. 3/4 images;
* ``target-*.json`` (from ``target --out``): one row per run and its figures;
* ``compare.json`` (from ``compare --out``): the comparison table, a box plot
  of the targeting error per configuration and the Fig. 5 images;
* ``results.csv`` (from ``sweep --out``): the sweep summary and a box plot of
  the targeting error per grid point.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ParameterError
from ..experiments.comparison import ComparisonResult, format_markdown
from ..experiments.sweep_results import SweepResult, format_summary
from ..experiments.targeting_result import TargetingResult
from ..experiments.tracking_result import format_table, load_tracking, summarise
from ..io.archive import save_figure

__all__ = ["make_report"]


def _track_section(d: Path) -> list[str]:
    results = load_tracking(d)
    summary = summarise(results)
    rates = results[0].settings.rates_hz
    lines = ["## Tracking experiment (Table II)", "",
             f"Seeds {summary['seeds']}, motion `{summary['motion']}`, UKF `{summary['motion_model']}`.",
             "", "```", format_table(summary, rates), "```", ""]
    for img in sorted(d.glob("fig3_*.png")) + sorted(d.glob("fig4_*.png")):
        lines += [f"![{img.stem}]({img.name})", ""]
    return lines


def _target_section(d: Path, files: list[Path]) -> list[str]:
    lines = ["## Targeting runs", "", "| run | error (mm) | reached | max stretch (mm) | limits | controller ms |",
             "|---|---|---|---|---|---|"]
    runs = [TargetingResult.load(f) for f in files]
    for r in runs:
        s = r.summary()
        lines.append(f"| {r.name} | {s['targeting_error_mm']:.3f} | {s['reached']} | {s['max_tissue_stretch_mm']:.2f} "
                     f"| {'ok' if s['limits_respected'] else 'EXCEEDED'} | {s['controller_ms']['median']:.2f} |")
    lines.append("")
    for r in runs:
        for suffix in ("fig5", "paths", "velocity"):
            img = d / f"{r.name}-{suffix}.png"
            if img.exists():
                lines += [f"![{img.stem}]({img.name})", ""]
    return lines


def _compare_section(d: Path, written: list[Path]) -> list[str]:
    result = ComparisonResult.load(d)
    lines = ["## Controller comparison", "", format_markdown(result), ""]
    if result.errors_by_configuration():
        p = save_figure(result.plot(motion="errors"), d / "report_compare_errors.png")
        written.append(p)
        lines += [f"![targeting error per configuration]({p.name})", ""]
    for img in sorted(d.glob("fig5_*.png")):
        lines += [f"![{img.stem}]({img.name})", ""]
    return lines


def _sweep_section(d: Path, written: list[Path]) -> list[str]:
    result = SweepResult.load(d)
    lines = ["## Sweep", "", format_summary(result.summary()), ""]
    failed = [r for r in result.rows if r["status"] != "ok"]
    if failed:
        lines += [f"{len(failed)} failed trials: " + "; ".join(f"{r['trial_id']} (seed {r['seed']}): {r['error']}"
                                                               for r in failed), ""]
    if result.errors_by_point():
        p = save_figure(result.plot(), d / "report_sweep_errors.png")
        written.append(p)
        lines += [f"![targeting error per grid point]({p.name})", ""]
    return lines


def make_report(directory: str | Path) -> list[Path]:
    """Write ``report.md`` (and its box-plot figures) in ``directory`` from the results saved there.

    Returns the written paths.  Raises :class:`ParameterError` if nothing is recognised.
    """
    d = Path(directory)
    if not d.is_dir():
        raise ParameterError("directory", str(d), "an existing results directory")
    written: list[Path] = []
    parts = [f"# mpc-needle report: {d.name}", ""]
    if (d / "track.json").exists():
        parts += _track_section(d)
    targets = TargetingResult.find(d)
    if targets:
        parts += _target_section(d, targets)
    if (d / "compare.json").exists():
        parts += _compare_section(d, written)
    if (d / "results.csv").exists():
        parts += _sweep_section(d, written)
    if len(parts) == 2:
        raise ParameterError("directory", str(d), "a directory with track.json, target-*.json, compare.json or "
                             "results.csv")
    p = d / "report.md"
    p.write_text("\n".join(parts))
    return [p, *written]
