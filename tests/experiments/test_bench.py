"""``mpc-needle bench --quick --json`` runs and reports every documented key, each finite.

No timing is asserted (the machines are shared and noisy): the benchmark's
figures are read off its output.  It takes 44 s with a warm code cache and 5 min
with an empty one on 2 cores (it compiles the generated code of four
discretisations and runs whole experiments), so it is
marked ``slow``; run it before changing the bench (``.ci/run`` leaves it out for time).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mpc_needle.experiments.bench import QUICK_SKIPS, ROWS, SEGMENT_COUNTS, TARGETS, format_table

PERFORMANCE = (Path(__file__).resolve().parents[2] / "docs" / "guide" / "performance.md").read_text()


def _numbers(value) -> list[float]:
    if isinstance(value, dict):
        return [x for v in value.values() for x in _numbers(v)]
    return [float(value)]


@pytest.mark.slow
def test_bench_quick_json_has_every_documented_key_finite():
    proc = subprocess.run([sys.executable, "-m", "mpc_needle", "bench", "--quick", "--json"], capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    documented = {key for _, key, _ in ROWS} | set(TARGETS) | {"segments_update_ms", "segments_jacobian_ms"}
    assert res["quick"] is True
    missing = documented - set(res) - QUICK_SKIPS  # the default compare is left out of --quick
    assert not missing, f"documented keys missing: {sorted(missing)}"
    for key in documented & set(res):
        values = _numbers(res[key])
        assert values and all(math.isfinite(v) and v >= 0 for v in values), (key, res[key])
    assert set(res["segments_update_ms"]) == {str(n) for n in SEGMENT_COUNTS}
    assert res["segments"] == 13 and res["machine"]["cpus"] >= 1
    # every key of the table is one the run produced, or one --quick skips (and says so), and the table prints
    table = format_table(res)
    assert "n/a" not in table and f"{res['segments']} segments" in table
    assert table.count("not run") == len(QUICK_SKIPS & {key for _, key, _ in ROWS})


def test_every_bench_key_the_guide_names_is_produced():
    """The guide's performance page names keys in backticks; each must be a key of the benchmark."""
    section = PERFORMANCE
    named = set(re.findall(r"`([a-z0-9_]+_(?:ms|s|x))`", section))
    produced = {key for _, key, _ in ROWS} | set(TARGETS) | {"segments_update_ms", "segments_jacobian_ms"}
    assert named <= produced, sorted(named - produced)
