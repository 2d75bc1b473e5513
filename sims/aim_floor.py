"""The perception floor of a targeting scenario: how far the true tip would still miss if the controller put its
estimate of the tip exactly on its aim.

Usage (from an installed mpc-needle)::

    python sims/aim_floor.py sims/scenarios/breathing-embedded.toml --seeds 20 --first-seed 200 [--rate 1]

Each trial runs as ``mpc-needle target --scenario FILE --controller C --seed S`` does.  At its end, in the plane
across the surface normal (mm):

- ``error``: the true tip minus the true target (the trial's targeting error);
- ``control``: the controller's estimate of the tip (the model tip plus the visual tip correction) minus its aim
  (the target as last measured): what the controller left;
- ``floor``: ``error`` minus ``control``, the error of the estimated tip relative to the estimated target.  A
  controller that closed ``control`` exactly would miss by this much.

Prints, per controller, the means ± std over the seeds and the largest mean error a controller could reach if it
were 30 % below the reactive law's (issue 15's target), beside the mean floor.  About 10 s per trial (one core).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from mpc_needle.experiments.functions import load_experiment_functions
from mpc_needle.experiments.scenario import load_scenario
from mpc_needle.experiments.targeting import build_targeting_loop
from mpc_needle.model.tissue_stretch import lateral_basis


def decompose(settings, functions) -> tuple[float, float, float]:
    """(error, control, floor) of one trial at its end, mm (see the module notes)."""
    loop, _, _ = build_targeting_loop(settings, functions)
    while not loop.done:
        loop.step()
    across = lateral_basis(loop.plant.surface_normal)
    error = across @ (loop.plant.model.state.tip - loop.true_target_m())
    estimate = loop.model.state.tip + (loop.tip_bias.bias_m if loop.tip_bias is not None else 0.0)
    control = across @ (estimate - loop.target_m)
    return tuple(1e3 * float(np.linalg.norm(v)) for v in (error, control, error - control))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="a scenario file (sims/scenarios/*.toml)")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=200)
    ap.add_argument("--rate", type=float, default=1.0, help="imaging rate, Hz [1]")
    ap.add_argument("--controllers", default="reactive,predictive")
    args = ap.parse_args()
    if args.seeds < 2:
        ap.error(f"--seeds must be at least 2 (a standard deviation needs two), not {args.seeds}")
    base = replace(load_scenario(args.scenario), rate_hz=args.rate)
    funs = load_experiment_functions(base)
    rows = {}
    for controller in args.controllers.split(","):
        rows[controller] = np.array([decompose(replace(base, controller=controller, seed=seed), funs)
                                     for seed in range(args.first_seed, args.first_seed + args.seeds)])
    print(f"{args.scenario}, {args.rate:g} Hz, seeds {args.first_seed}–{args.first_seed + args.seeds - 1}")
    print("| controller | error (mm) | control (mm) | floor (mm) |")
    print("|---|---|---|---|")
    for controller, a in rows.items():
        cells = [f"{a[:, i].mean():.3f} ± {a[:, i].std(ddof=1):.3f}" for i in range(3)]
        print(f"| {controller} | " + " | ".join(cells) + " |")
    if "reactive" in rows:
        print(f"30 % below the reactive law's mean error: {0.7 * rows['reactive'][:, 0].mean():.3f} mm; "
              + ", ".join(f"{c}'s mean floor {a[:, 2].mean():.3f} mm" for c, a in rows.items()))


if __name__ == "__main__":
    main()
