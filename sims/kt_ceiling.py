"""The ceiling of a K_T state in the UKF: update cases 4 and 5 with the estimator's K_T at the paper's value, at
the plant's own (what a perfect K_T state would converge to), and wrong by a factor 2 either way.

Usage (from an installed mpc-needle)::

    python sims/kt_ceiling.py --seeds 10 --first-seed 0

The plant is ``realistic`` (K_T drawn per layer from the tissue file's spread); the plant's own K_T is its
layers' depth-weighted mean over the first 10 cm (the insertion).  Prints, per case and rate, the mean position
and prediction errors (mm) of each estimator K_T over the seeds, and the paired difference of the plant's own
against the paper's ± its standard error.  About 2 s per seed and K_T on the point tracker (one core).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from mpc_needle.experiments.functions import load_experiment_functions
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_settings import TrackingSettings
from mpc_needle.sim.plant_settings import PLANT_PRESETS

DEPTH_M = 0.10
KEYS = [(case, rate) for case in ("4", "5") for rate in ("30", "1")]


def plant_stiffness(draw: dict) -> float:
    """The depth-weighted mean K_T (N/m²) of a realistic plant's layers over the first ``DEPTH_M`` of tissue."""
    k = np.array(draw["layer_stiffnesses_n_per_m2"])
    edges = np.minimum(np.r_[0.0, draw["layer_boundaries_m"], np.inf], DEPTH_M)
    return float(np.sum(k * np.diff(edges)) / DEPTH_M)


def errors(settings: TrackingSettings, functions) -> dict:
    """(position, prediction) mean errors (mm) of cases 4 and 5 at 30 and 1 Hz."""
    cases = run_tracking(settings, cases=(4, 5), functions=functions).summary()["cases"]
    return {k: (cases[k[0]][k[1]]["position_error_mm"][0], cases[k[0]][k[1]]["prediction_error_mm"][0])
            for k in KEYS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args()
    if args.seeds < 2:
        ap.error(f"--seeds must be at least 2 (a paired standard error needs two), not {args.seeds}")
    base = TrackingSettings(insertion_depth_m=DEPTH_M)
    base = replace(base, phantom=replace(base.phantom, plant=PLANT_PRESETS["realistic"]))
    funs = load_experiment_functions(base)
    paper = base.model_stiffness_n_per_m2
    rows: dict[str, list] = {"paper": [], "plant's own": [], "paper / 2": [], "paper x 2": []}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        s = replace(base, seed=seed)
        draw = run_tracking(s, cases=(1,), functions=funs).summary()["phantom"]["plant"]["draw"]
        for name, kt in (("paper", paper), ("plant's own", plant_stiffness(draw)), ("paper / 2", paper / 2),
                         ("paper x 2", paper * 2)):
            rows[name].append(errors(replace(s, model_stiffness_n_per_m2=kt), funs))
    print("| estimator K_T | " + " | ".join(f"case {c}, {r} Hz: position / prediction (mm)" for c, r in KEYS) + " |")
    print("|---" * (len(KEYS) + 1) + "|")
    for name, runs in rows.items():
        cells = [f"{np.mean([r[k][0] for r in runs]):.3f} / {np.mean([r[k][1] for r in runs]):.3f}" for k in KEYS]
        print(f"| {name} | " + " | ".join(cells) + " |")
    cells = []
    for k in KEYS:
        d = np.array([o[k][0] - p[k][0] for o, p in zip(rows["plant's own"], rows["paper"])])
        cells.append(f"{d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}")
    print("| plant's own − paper, position, paired ± SE | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
