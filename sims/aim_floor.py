"""The perception floor of a targeting scenario: how far the true tip would still miss if the controller put its
estimate of the tip exactly on its aim.

Usage (from an installed mpc-needle)::

    python sims/aim_floor.py sims/scenarios/breathing-embedded.toml --seeds 20 --first-seed 200 --rate 1 \
        [--controllers reactive,predictive]

Each trial runs as ``mpc-needle target --scenario FILE --controller C --seed S [--rate R]`` does (``--rate``
overrides the scenario's imaging rate; the UKF is as the scenario sets it, on by default).  At its end, in the
plane across the surface normal (mm):

- ``error``: the true tip minus the true target (the trial's targeting error);
- ``control``: the controller's estimate of the tip (the model tip plus the visual tip correction) minus its aim
  (the target as last measured): what the controller left;
- ``floor``: ``error`` minus ``control``, the error of the estimated tip relative to the estimated target.  Had
  the controller closed ``control`` exactly along the same path, it would have missed by this much.

The three are lengths of vectors, so ``error`` is not their sum; the floor is measured along each controller's
own path, so it differs between controllers.

Prints, per controller, the means ± std over the seeds and the largest mean error a controller could reach if it
were 30 % below the reactive law's (issue 15's target), beside the mean floor.  About 10 s per trial (one core).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from mpc_needle.experiments.functions import load_experiment_functions
from mpc_needle.experiments.scenario import load_scenario
from mpc_needle.experiments.targeting import aim_decomposition, build_targeting_loop
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.model.codegen.build import ModelFunctions


def decompose(settings: TargetingSettings, functions: tuple[ModelFunctions, ModelFunctions]
              ) -> tuple[float, float, float]:
    """Run one trial and return its (error, control, floor) at the end, mm (see the module notes).

    Parameters
    ----------
    settings : TargetingSettings
        The trial.
    functions : (ModelFunctions, ModelFunctions)
        The generated code of the estimator's and the plant's discretisations (:func:`load_experiment_functions`).
    """
    loop, _, _ = build_targeting_loop(settings, functions)
    while not loop.done:
        loop.step()
    error, control = aim_decomposition(loop, loop.true_target_m())
    return tuple(1e3 * float(np.linalg.norm(v)) for v in (error, control, error - control))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="a scenario file (sims/scenarios/*.toml)")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=200)
    ap.add_argument("--rate", type=float, default=None, help="imaging rate, Hz [the scenario's]")
    ap.add_argument("--controllers", default="reactive,predictive")
    args = ap.parse_args()
    if args.seeds < 2:
        ap.error(f"--seeds must be at least 2 (a standard deviation needs two), not {args.seeds}")
    base = load_scenario(args.scenario)
    if args.rate is not None:
        base = replace(base, rate_hz=args.rate)  # validated by the settings
    controllers = args.controllers.split(",")
    if len(set(controllers)) != len(controllers):
        ap.error(f"--controllers names a controller twice: {args.controllers}")
    for controller in controllers:
        replace(base, controller=controller)  # a bad name fails here, before any trial runs
    funs = load_experiment_functions(base)
    rows = {}
    for controller in controllers:
        rows[controller] = np.array([decompose(replace(base, controller=controller, seed=seed), funs)
                                     for seed in range(args.first_seed, args.first_seed + args.seeds)])
    print(f"{args.scenario}, {base.rate_hz:g} Hz, UKF {'on' if base.ukf else 'off'}, "
          f"seeds {args.first_seed}–{args.first_seed + args.seeds - 1}")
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
