"""The results of a sweep: ``results.csv`` (one row per finished trial), its summary, and :class:`SweepResult`.

* Each finished trial appends one row (:data:`COLUMNS`) to ``results.csv``,
  flushed to disk, so an interrupted sweep keeps what finished.
* The summary (``summary.csv``, ``summary.md``, ``summary.json``) is computed
  from the rows sorted by trial, so it is identical whatever the engine, the
  number of workers or the completion order.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.archive import read_json
from .sweep_spec import GRID_KEYS, SweepSpec

__all__ = ["METRICS", "COLUMNS", "ResultsTable", "read_results", "summarise_rows", "write_summary",
           "format_summary", "SweepResult", "finished_trials", "repair_table"]

#: Per-trial numbers in the results table (from ``TargetingResult.summary``).
METRICS = ("targeting_error_mm", "reached", "final_depth_error_mm", "max_tissue_stretch_mm", "base_path_length_mm",
           "limits_respected", "clipped_commands", "ruckig_errors", "duration_s", "stiffness_n_per_m2")
COLUMNS = ("trial_id", *GRID_KEYS, "seed", "status", "error", *METRICS, "controller_ms_median", "seconds")


def repair_table(path: Path) -> None:
    """Cut a results table back to its last complete row (a sweep killed mid-write leaves half a line)."""
    if not path.is_file():
        return
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    lines = text.splitlines(keepends=True)
    if lines:
        n = len(next(csv.reader([lines[0]])))
        text = "".join([lines[0]] + [ln for ln in lines[1:] if len(next(csv.reader([ln]))) == n])
    path.write_text(text)


def finished_trials(path: Path) -> set[str]:
    """The trial ids already in a results table."""
    if not path.is_file():
        return set()
    with path.open(newline="") as fh:
        return {r["trial_id"] for r in csv.DictReader(fh)}


class ResultsTable:
    """results.csv, appended one row at a time and flushed, so an interrupted sweep keeps what finished."""

    def __init__(self, path: Path, fresh: bool = False) -> None:
        new = fresh or not path.is_file() or path.stat().st_size == 0
        self._fh = path.open("w" if fresh else "a", newline="")
        self._w = csv.DictWriter(self._fh, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            self._w.writeheader()
            self._fh.flush()

    def write(self, row: dict) -> None:
        self._w.writerow(row)
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def _typed_grid(r: dict) -> None:
    if r.get("rate_hz") not in ("", None):
        r["rate_hz"] = float(r["rate_hz"])
    if r.get("ukf") not in ("", None):
        r["ukf"] = r["ukf"] == "True"
    k = r.get("phantom_stiffness_n_per_m2")
    if k not in ("", None, "drawn"):
        r["phantom_stiffness_n_per_m2"] = float(k)


def read_results(out_dir: str | Path, spec: SweepSpec | None = None) -> list[dict]:
    """Rows of ``results.csv``, typed, the last one per trial.  With a spec: in its trial order, rows of
    other trials dropped; without: sorted by grid values and seed."""
    by_id: dict = {}
    with (Path(out_dir) / "results.csv").open(newline="") as fh:
        for r in csv.DictReader(fh):
            _typed_grid(r)
            for k in ("seed", "clipped_commands", "ruckig_errors"):
                r[k] = int(r[k]) if r[k] not in ("", None) else None
            for k in ("targeting_error_mm", "final_depth_error_mm", "max_tissue_stretch_mm", "base_path_length_mm",
                      "duration_s", "stiffness_n_per_m2", "controller_ms_median", "seconds"):
                r[k] = float(r[k]) if r[k] not in ("", None) else None
            for k in ("reached", "limits_respected"):
                r[k] = r[k] == "True" if r[k] not in ("", None) else None
            by_id[r["trial_id"]] = r
    if spec is not None:
        return [by_id[t.trial_id] for t in spec.trials() if t.trial_id in by_id]
    return sorted(by_id.values(), key=lambda r: (tuple((type(r[k]).__name__, r[k]) for k in GRID_KEYS), r["seed"]))


def summarise_rows(rows: list[dict]) -> list[dict]:
    """Per grid point: targeting error mean, std, median, max; success rate; stretch; failures."""
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple((k, r[k]) for k in GRID_KEYS if r[k] not in ("", None)), []).append(r)
    out = []
    for key, g in groups.items():
        ok = [r for r in g if r["status"] == "ok"]
        err = np.array([r["targeting_error_mm"] for r in ok])
        st = np.array([r["max_tissue_stretch_mm"] for r in ok])
        out.append({**dict(key), "trials": len(g), "failed": len(g) - len(ok),
                    "error_mean_mm": _f(err.mean()) if len(ok) else None,
                    "error_std_mm": _f(err.std()) if len(ok) else None,
                    "error_median_mm": _f(np.median(err)) if len(ok) else None,
                    "error_max_mm": _f(err.max()) if len(ok) else None,
                    # a failed trial counts as a miss
                    "success_rate": _f(np.mean([r["status"] == "ok" and bool(r["reached"]) for r in g])),
                    "stretch_max_mm": _f(st.max()) if len(ok) else None,
                    "limits_respected": all(r["limits_respected"] for r in ok) if ok else None})
    return out


def _f(x) -> float:
    return float(x) if math.isfinite(float(x)) else None


def write_summary(out_dir: str | Path, spec: SweepSpec | None = None) -> list[Path]:
    """Write ``summary.json``, ``summary.csv`` and ``summary.md`` from ``results.csv``."""
    out = Path(out_dir)
    summary = summarise_rows(read_results(out, spec))
    paths = [out / "summary.json", out / "summary.csv", out / "summary.md"]
    paths[0].write_text(json.dumps(summary, indent=1, allow_nan=False))
    if summary:
        with paths[1].open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(summary[0]))
            w.writeheader()
            w.writerows(summary)
    paths[2].write_text(format_summary(summary) + "\n")
    return paths


def format_summary(summary: list[dict]) -> str:
    """Markdown table of a sweep summary."""
    if not summary:
        return "(no trials)"
    keys = [k for k in GRID_KEYS if k in summary[0]]
    head = "| " + " | ".join(keys) + " | trials | failed | error mean ± std (mm) | median | max | success | " \
        "max stretch (mm) | limits |"
    lines = [head, "|" + "---|" * (len(keys) + 8)]
    for s in summary:
        def num(x, fmt="{:.2f}"):
            return "n/a" if x is None else fmt.format(x)
        lines.append("| " + " | ".join(str(s[k]) for k in keys) +
                     f" | {s['trials']} | {s['failed']} | {num(s['error_mean_mm'])} ± {num(s['error_std_mm'])} | "
                     f"{num(s['error_median_mm'])} | {num(s['error_max_mm'])} | "
                     f"{num(s['success_rate'] and 100 * s['success_rate'], '{:.0f} %')} | "
                     f"{num(s['stretch_max_mm'])} | "
                     f"{'n/a' if s['limits_respected'] is None else 'ok' if s['limits_respected'] else 'EXCEEDED'} |")
    return "\n".join(lines)




@dataclass(frozen=True)
class SweepResult:
    """A sweep's rows and its summary, as read from its output directory.

    Attributes
    ----------
    directory : Path
    rows : list of dict
        The typed rows of ``results.csv`` (last one per trial).
    spec : dict
        The spec as recorded in ``sweep.json`` (empty if that file is missing).
    """

    directory: Path
    rows: list
    spec: dict

    @classmethod
    def load(cls, directory: str | Path) -> "SweepResult":
        """Read ``results.csv`` (and ``sweep.json``) of a sweep's output directory."""
        d = Path(directory)
        meta = read_json(d / "sweep.json") if (d / "sweep.json").is_file() else {}
        return cls(d, read_results(d), meta.get("spec", {}))

    def summary(self) -> list[dict]:
        """Per grid point: error statistics, success rate, stretch, failures (see :func:`summarise_rows`)."""
        return summarise_rows(self.rows)

    def errors_by_point(self) -> dict[str, list[float]]:
        """Targeting errors (mm) of the finished trials, per grid point label."""
        groups: dict = {}
        for r in self.rows:
            if r["status"] != "ok":
                continue
            key = " ".join(str(r[k]) for k in GRID_KEYS if r[k] not in ("", None))
            groups.setdefault(key, []).append(r["targeting_error_mm"])
        return groups

    def plot(self, ax=None):
        """Box plot of the targeting error per grid point (``ax``: one axes or None); returns the figure."""
        from ..plotting.distributions import plot_error_distribution

        return plot_error_distribution(self.errors_by_point(), ax=ax, title="targeting error per grid point")

    def save(self, out_dir: str | Path) -> list[Path]:
        """Write ``results.csv`` and the summary files into ``out_dir``; returns the paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        table = ResultsTable(out / "results.csv", fresh=True)
        try:
            for r in self.rows:
                table.write(r)
        finally:
            table.close()
        return [out / "results.csv", *write_summary(out)]
