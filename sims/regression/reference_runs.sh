#!/usr/bin/env bash
# The reference runs of the layout and performance issues: every number they write must stay the same (bitwise)
# across refactorings.  Usage: sims/regression/reference_runs.sh OUT_DIR [--all]
#   (--all also runs the default compare and the smoke sweep, about 4 minutes more).
# Compare two output directories with: python sims/regression/compare_runs.py BEFORE AFTER
# Re-baselined once for issue 27 (2026-12-22), whose changes may move numbers where the statistics hold: the
# shape, track and reactive runs are unchanged; the predictive ones (target-predictive-*, target-breath-0) change
# because the spline's monomials are one vectorised power (SplineBasis.monomials): 81 of 200 000 evaluations
# differ from the per-power loop in the last bit (2.2e-16 relative), which the MPC's closed loop carries to
# millimetres in breathing (target-breath-0: 1.93 -> 0.10 mm).  Reference outputs from before that change are
# not comparable with later ones.  The closed-loop runs name the paper's random walk (their default when the
# references were made), so that a change of the closed-loop default motion model does not move them.
set -euo pipefail
out=${1:?usage: reference_runs.sh OUT_DIR [--all]}
here=$(cd "$(dirname "$0")/../.." && pwd)
mn=${MN:-mpc-needle}
mkdir -p "$out"
cd "$out"
$mn shape --steps insert:0.10 --json > shape1.json
$mn shape --steps insert:0.02,shift-y:0.002,insert:0.08 --json > shape2.json
$mn shape --steps insert:0.02,shift-y:-0.002,insert:0.08 --json > shape3.json
$mn shape --tip symmetric --steps insert:0.02,shift-y:0.002,insert:0.08 --json > shape2s.json
$mn track --seed 0 --json --out track0 > track0.json
$mn track --seed 1 --json --out track1 > track1.json
$mn target --plant ideal --seed 3 --rate 1 --motion-model random-walk --json --out target3 > target3.json
for s in 0 1; do for c in reactive predictive; do
  $mn target --plant ideal --seed $s --rate 1 --controller $c --motion-model random-walk --json --out target-$c-$s > target-$c-$s.json
done; done
$mn target --plant ideal --seed 0 --rate 30 --motion breathing --controller predictive --motion-model periodic --json \
  > target-breath-0.json
if [ "${2:-}" = "--all" ]; then
  $mn compare --seeds 2 --motion-model random-walk --json --out compare > compare.json
  $mn sweep "$here/sims/sweep-smoke.toml" --out sweep-smoke --quiet --json > sweep.json
fi
