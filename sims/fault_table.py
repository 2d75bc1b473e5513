"""Tracking errors under each injected fault (issue 6): cases 3-5 at 30 and 1 Hz, pooled over seeds.

Usage::

    python sims/fault_table.py [--seeds 5] [--motion manual] [--json]

For each fault preset of :data:`mpc_needle.sim.faults.FAULT_PRESETS` (and all of
them together) the tracking experiment runs on the same seeds as the clean
run; the table gives the tip position error and the 1 cm prediction error
(mean ± std over all frames, mm, against the clean measured tip), the points
the estimator rejected, its repairs and gate bypasses, and the frames that
arrived out of order.  For dropouts the position error inside and outside
the dropout windows is given too.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from mpc_needle.experiments.functions import load_experiment_functions
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_settings import TrackingSettings
from mpc_needle.sim.faults import FAULT_PRESETS, faults_from_names
from mpc_needle.sim.phantom import PhantomSettings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--motion", default="manual")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    base = TrackingSettings(phantom=PhantomSettings(motion=args.motion))
    funs = load_experiment_functions(base)
    rows = []
    for name in ["none", *FAULT_PRESETS, "all"]:
        faults = faults_from_names(name)
        runs = [run_tracking(TrackingSettings(seed=seed, phantom=base.phantom, faults=faults), cases=(3, 4, 5),
                             functions=funs) for seed in range(args.seeds)]
        for case in (3, 4, 5):
            for rate in (30.0, 1.0):
                cr = [r.runs[(case, rate)] for r in runs]
                pos = np.concatenate([c.position_error_m for c in cr]) * 1e3
                pred = np.concatenate([c.prediction_error_m for c in cr]) * 1e3
                drop = np.concatenate([[faults.in_dropout(t) for t in r.recording.times_s] for r in runs])
                row = {"faults": name, "case": case, "rate_hz": rate,
                       "position_mm": [round(float(pos.mean()), 3), round(float(pos.std()), 3)],
                       "prediction_mm": [round(float(pred.mean()), 3), round(float(pred.std()), 3)],
                       "rejected_points": int(sum(c.rejected_points for c in cr)),
                       "repairs_and_bypasses": int(sum(c.covariance_repairs for c in cr)),
                       "rewinds": int(sum(c.timeline.get("rewinds", 0) for c in cr)),
                       "dropped_late": int(sum(c.timeline.get("dropped_late", 0) for c in cr))}
                if drop.any():
                    row["position_in_dropout_mm"] = round(float(pos[drop].mean()), 3)
                    row["position_outside_dropout_mm"] = round(float(pos[~drop].mean()), 3)
                rows.append(row)
    if args.json:
        print(json.dumps(rows))
        return
    print(f"Tracking under faults: motion {args.motion}, seeds 0..{args.seeds - 1}, errors in mm (mean ± std)")
    print("| faults | case | rate | position | 1 cm prediction | rejected | repairs/bypasses | rewinds | "
          "position in / outside dropouts |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        d = (f"{r['position_in_dropout_mm']:.2f} / {r['position_outside_dropout_mm']:.2f}"
             if "position_in_dropout_mm" in r else "")
        print(f"| {r['faults']} | {r['case']} | {r['rate_hz']:g} Hz | "
              f"{r['position_mm'][0]:.2f} ± {r['position_mm'][1]:.2f} "
              f"| {r['prediction_mm'][0]:.2f} ± {r['prediction_mm'][1]:.2f} | {r['rejected_points']} | "
              f"{r['repairs_and_bypasses']} | {r['rewinds']} | {d} |")


if __name__ == "__main__":
    main()
