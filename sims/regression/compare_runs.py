"""Compare two directories written by ``reference_runs.sh``: every number identical, timings aside.

Usage: ``python sims/regression/compare_runs.py BEFORE AFTER``.  Every number of every JSON, ``.npz``, CSV and
Markdown file of BEFORE is compared with ``==`` (NaN equal to NaN) against the same file of AFTER.  Wall times,
controller step times, provenance and the sweep's trial ids are left out; keys that only AFTER has are allowed
(new outputs).  Exits with status 1 and lists the differences if there are any.
"""

from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path

import numpy as np

#: Keys whose values are timings, provenance or identifiers, not results.
TIMING = {"seconds", "controller_ms", "qp_solve_ms", "controller_ms_median", "created_utc", "git_revision",
          "provenance", "step_ms", "wall_s", "runs", "trial_ids", "frame_ms", "full_frame_ms"}
#: Grid columns of a sweep's results.csv (its rows are matched on them, not on the trial id).
GRID = ("needle", "tissue", "phantom_stiffness_n_per_m2", "motion", "rate_hz", "controller", "ukf", "motion_model",
        "seed")


def compare(a, b, path: str, errors: list[str]) -> None:
    """Append to ``errors`` every difference between the JSON-like values ``a`` (before) and ``b`` (after)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a:
            if k in TIMING:
                continue
            if k not in b:
                errors.append(f"{path}.{k}: missing after")
            else:
                compare(a[k], b[k], f"{path}.{k}", errors)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            errors.append(f"{path}: length {len(a)} vs {len(b)}")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            compare(x, y, f"{path}[{i}]", errors)
    elif a != b:
        errors.append(f"{path}: {a!r} vs {b!r}")


def _npz(f: Path, g: Path, rel: Path, errors: list[str]) -> None:
    za, zb = np.load(f), np.load(g)
    for k in za.files:
        if k in TIMING:
            continue
        if k not in zb.files:
            errors.append(f"{rel}:{k} missing after")
            continue
        x, y = za[k], zb[k]
        if x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            diff = np.max(np.abs(x - y)) if x.shape == y.shape and x.dtype.kind in "fi" else "shape/dtype"
            errors.append(f"{rel}:{k} differs (max abs {diff})")


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        rows = [{k: v for k, v in r.items() if k != "trial_id"} for r in csv.DictReader(fh)]
    return sorted(rows, key=lambda r: tuple(r.get(k, "") for k in GRID))


def _without_timings(text: str) -> str:
    """A comparison table without its last column (controller ms median / p95)."""
    return re.sub(r"\| [0-9.]+ / [0-9.]+ \|$", "|", text, flags=re.M)


def main(before: str, after: str) -> int:
    B, A = Path(before), Path(after)
    errors: list[str] = []
    n = 0
    for f in sorted(B.rglob("*")):
        if f.is_dir() or f.suffix == ".png":
            continue
        rel = f.relative_to(B)
        g = A / rel
        if not g.exists():
            errors.append(f"{rel}: missing after")
            continue
        n += 1
        if f.suffix == ".json":
            ta, tb = f.read_text(), g.read_text()
            if ta.strip():
                compare(json.loads(ta), json.loads(tb), str(rel), errors)
        elif f.suffix == ".npz":
            _npz(f, g, rel, errors)
        elif f.suffix == ".csv":
            compare(_rows(f), _rows(g), str(rel), errors)
        elif f.suffix == ".md" and _without_timings(f.read_text()) != _without_timings(g.read_text()):
            errors.append(f"{rel}: text differs")
    print(f"compared {n} files; {len(errors)} differences")
    for e in errors[:60]:
        print("  ", e)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
