"""Old code against new on the same seeds: the paired check of a change that is allowed to move the numbers.

    python sims/paired_check.py OLD_DIR NEW_DIR [--markdown FILE]

OLD_DIR and NEW_DIR are two ``mpc-needle compare`` output directories (``compare.json``) of the same
configurations and seeds, one run with the code before the change and one with the code after it.  Per
configuration (scenario, motion, controller, UKF, rate), over the seeds both have, with d_s = e_new(s) - e_old(s)
the paired difference of the targeting error (mm):

* non-inferior: mean d <= max(2 SE, 0.05 mm), SE = std(d, ddof=1) / sqrt(n);
* success (error < 1 mm at the target depth, no clearance violation, the phantom's stretch within its bound)
  lower by at most 1 trial in 20;
* no new violation: the trials past the stretch bound, and with a clearance violation, not more than before.

Prints the table (Markdown) and exits with status 1 if a configuration fails a check.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from mpc_needle.experiments.comparison import trial_success

#: The smallest mean paired difference, mm, that counts against the new code whatever its standard error.
MIN_MARGIN_MM = 0.05


def _key(row: dict) -> tuple:
    return (row.get("scenario") or "", row["motion"], row["controller"], bool(row["ukf"]), float(row["rate_hz"]))


def _trials(directory: Path) -> dict[tuple, dict[int, dict]]:
    """The trials of a comparison, by configuration and seed (failed trials left out)."""
    data = json.loads((directory / "compare.json").read_text())
    out: dict[tuple, dict[int, dict]] = {}
    for row in data["trials"]:
        if "error" not in row:
            out.setdefault(_key(row), {})[int(row["seed"])] = row
    return out


def past_bound(row: dict) -> bool:
    """The phantom's stretch went past the run's safety bound."""
    bound = row.get("stretch_bound_mm")
    return bound is not None and row["max_tissue_stretch_mm"] > bound


def violates_clearance(row: dict) -> bool:
    """Some period was inside the obstacle's clearance."""
    return (row.get("clearance_violation_steps") or 0) > 0


def success(row: dict) -> bool:
    """The target reached within 1 mm, no clearance violation, the phantom's stretch within its bound."""
    return trial_success(row)


def check(old: dict[tuple, dict[int, dict]], new: dict[tuple, dict[int, dict]]) -> list[dict]:
    """One entry per configuration both have: the figures and the three verdicts."""
    out = []
    for key in sorted(set(old) & set(new)):
        seeds = sorted(set(old[key]) & set(new[key]))
        if not seeds:
            continue
        a = np.array([old[key][s]["targeting_error_mm"] for s in seeds])
        b = np.array([new[key][s]["targeting_error_mm"] for s in seeds])
        d = b - a
        n = len(d)
        se = float(np.std(d, ddof=1) / math.sqrt(n)) if n > 1 else math.inf
        succ = [sum(success(t[key][s]) for s in seeds) for t in (old, new)]
        past = [sum(past_bound(t[key][s]) for s in seeds) for t in (old, new)]
        clear = [sum(violates_clearance(t[key][s]) for s in seeds) for t in (old, new)]
        out.append({"key": key, "seeds": n, "first_seed": seeds[0], "old_mm": (float(a.mean()), float(a.std(ddof=1))),
                    "new_mm": (float(b.mean()), float(b.std(ddof=1))), "diff_mm": float(d.mean()), "se_mm": se,
                    "identical": int(np.sum(d == 0.0)),
                    "non_inferior": bool(d.mean() <= max(2 * se, MIN_MARGIN_MM)),
                    "success": succ, "success_ok": succ[1] >= succ[0] - math.ceil(n / 20),
                    "past_bound": past, "clearance": clear,
                    "violations_ok": past[1] <= past[0] and clear[1] <= clear[0]})
    return out


def markdown(rows: list[dict]) -> str:
    """The table of :func:`check`."""
    lines = ["| configuration | n | old (mm) | new (mm) | new − old (mm) | success old → new | past bound | "
             "clearance | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sc, motion, ctrl, ukf, rate = r["key"]
        name = f"{sc + ', ' if sc else ''}{motion}, {ctrl}, UKF {'on' if ukf else 'off'}, {rate:g} Hz"
        ok = r["non_inferior"] and r["success_ok"] and r["violations_ok"]
        lines.append(f"| {name} | {r['seeds']} | {r['old_mm'][0]:.3f} ± {r['old_mm'][1]:.3f} | "
                     f"{r['new_mm'][0]:.3f} ± {r['new_mm'][1]:.3f} | {r['diff_mm']:+.3f} ± {r['se_mm']:.3f} | "
                     f"{r['success'][0]} → {r['success'][1]} | {r['past_bound'][0]} → {r['past_bound'][1]} | "
                     f"{r['clearance'][0]} → {r['clearance'][1]} | {'pass' if ok else 'FAIL'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("old", type=Path, help="compare output directory of the code before the change")
    p.add_argument("new", type=Path, help="compare output directory of the code after it")
    p.add_argument("--markdown", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    for d in (args.old, args.new):
        if not (d / "compare.json").is_file():
            p.error(f"{d}: no compare.json (an `mpc-needle compare --out DIR` directory is expected)")
    rows = check(_trials(args.old), _trials(args.new))
    if not rows:
        p.error("the two comparisons share no configuration and seed")
    text = markdown(rows)
    print(text)
    print("(± after a mean: the standard deviation over the seeds; after the difference: its standard error)")
    if args.markdown:
        args.markdown.write_text(text + "\n")
    return 0 if all(r["non_inferior"] and r["success_ok"] and r["violations_ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
