"""Table II of the tracking experiment over many seeds, for several motion profiles and UKF motion models.

Usage (from an installed mpc-needle)::

    python sims/track_table2.py --seeds 10 --out results/table2.md

Prints (and writes) one Markdown table per (motion profile, motion model):
mean ± std over all frames of all seeds, mm, next to the paper's Table II.
About 5 s per seed and configuration on a 2-core machine.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from mpc_needle.experiments.functions import load_experiment_functions
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_result import CASES, PAPER_TABLE_II, summarise
from mpc_needle.experiments.tracking_settings import TrackingSettings
from mpc_needle.sim.phantom import PhantomSettings


def table(summary: dict) -> str:
    rows = ["| case | position 30 Hz | position 1 Hz | prediction 30 Hz | prediction 1 Hz |",
            "|---|---|---|---|---|"]
    for case, name in CASES.items():
        cells = []
        for field, idx in (("position_error_mm", 0), ("prediction_error_mm", 1)):
            for rate in ("30", "1"):
                m, s = summary["cases"][str(case)][rate][field]
                pm, ps = PAPER_TABLE_II[case][int(rate)][idx]
                cells.append(f"{m:.2f} ± {s:.2f} ({pm} ± {ps})")
        rows.append(f"| {case} {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--motions", default="manual,breathing,still")
    ap.add_argument("--motion-models", default="random-walk,constant-velocity,periodic")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    base = TrackingSettings()
    funs = load_experiment_functions(base)
    parts = [f"Table II over seeds {args.first_seed}..{args.first_seed + args.seeds - 1}: "
             "ours (paper), mean ± std over all frames, mm."]
    for motion in args.motions.split(","):
        for mm in args.motion_models.split(","):
            results = [run_tracking(replace(base, seed=args.first_seed + i, motion_model=mm,
                                            phantom=PhantomSettings(motion=motion)), functions=funs)
                       for i in range(args.seeds)]
            text = f"\n### motion `{motion}`, UKF `{mm}`\n\n" + table(summarise(results))
            print(text, flush=True)
            parts.append(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(parts) + "\n")


if __name__ == "__main__":
    main()
