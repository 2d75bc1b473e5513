"""Issue 28's free-breathing figure: tissue, target, tip and base lateral positions over time, for both
controllers on one seed of ``sims/scenarios/free-breathing.toml``.

Usage (from an installed mpc-needle)::

    python sims/free_breathing_figure.py --seed 0 --out free-breathing.png [--motion-model harmonic]

Each run is ``mpc-needle target --scenario sims/scenarios/free-breathing.toml --controller C --seed S`` (with
``--motion-model`` if given).  The lateral positions are along the breath's main direction (the principal axis of
the true tissue translation), relative to the target's start (the tissue's as a displacement), in mm
(:func:`mpc_needle.plotting.targeting.plot_breathing_following`).  About 30 s per run (one core).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from mpc_needle.experiments.scenario import load_scenario
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.plotting.targeting import plot_breathing_following

SCENARIO = Path(__file__).parent / "scenarios" / "free-breathing.toml"


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="the phantom's seed [%(default)s]")
    p.add_argument("--motion-model", default=None, help="UKF process model [the scenario's]")
    p.add_argument("--out", default="free-breathing.png", help="figure file [%(default)s]")
    args = p.parse_args(argv)
    base = load_scenario(SCENARIO)
    if args.motion_model:
        base = replace(base, motion_model=args.motion_model)
    runs = [run_targeting(replace(base, controller=c, seed=args.seed)) for c in ("reactive", "predictive")]
    fig = plot_breathing_following(runs)
    fig.suptitle(f"free breathing, seed {args.seed}, UKF {base.motion_model}", fontsize="small")
    out = Path(args.out)
    fig.savefig(out, dpi=120)
    for r in runs:
        sm = r.summary()
        print(f"{r.settings.controller}: {r.targeting_error_m * 1e3:.2f} mm, success {sm['success']}, "
              f"plant stretch {sm['max_tissue_stretch_mm']:.1f} mm")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
