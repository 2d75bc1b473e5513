"""Sweeps: spec validation, engines agree (local pool, Dask LocalCluster), resume, failing trials."""

import csv
import json
from pathlib import Path

import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.experiments.sweep import run_sweep
from mpc_needle.experiments.sweep_results import read_results, summarise_rows
from mpc_needle.experiments.sweep_spec import load_sweep

from .helpers import TIMING

SIMS = Path(__file__).resolve().parents[2] / "sims"


def _spec(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


SMALL = """
[sweep]
name = "small"
seeds = 2
[grid]
motion = ["still"]
controller = ["reactive"]
rate_hz = [30.0, 1.0]
[fixed]
target_depth_m = 0.015
target_lateral_m = 0.001
"""


@pytest.mark.parametrize("text, field", [
    ('[sweep]\nseeds = 1\n[grid]\nmotion = ["still"]\nspeed = [1]\n', "grid.speed"),
    ('[sweep]\nseeds = 0\n[grid]\nmotion = ["still"]\n', "sweep.seeds"),
    ('[sweep]\n[grid]\nmotion = ["wobbly"]\n', "motion"),
    ('[sweep]\n[grid]\nrate_hz = [7.0]\n', "rate"),
    ('[sweep]\n[grid]\nukf = ["yes"]\n', "grid.ukf"),
    ('[sweep]\n[grid]\nmotion = ["still"]\n[fixed]\nseed = 3\n', "fixed.seed"),
    ('[sweep]\n[grid]\nmotion = ["still"]\n[other]\nx = 1\n', "tables"),
])
def test_spec_errors_name_the_file_and_the_field(tmp_path, text, field):
    p = _spec(tmp_path, text)
    with pytest.raises(ParameterError) as exc:
        load_sweep(p)
    assert field in str(exc.value) and str(p) in str(exc.value)


def _numbers(out):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in read_results(out)]


@pytest.mark.slow  # 20 s (a Dask LocalCluster's start-up and eight trials twice): CI's time budget
def test_local_pool_and_dask_local_cluster_give_identical_results(tmp_path):
    spec = load_sweep(SIMS / "sweep-smoke.toml")
    assert len(spec.trials()) == 8
    a = run_sweep(spec, tmp_path / "local", workers=2, quiet=True)
    b = run_sweep(spec, tmp_path / "dask", dask_local=2, quiet=True)
    assert a.failed == b.failed == 0 and a.ran == b.ran == 8
    assert _numbers(tmp_path / "local") == _numbers(tmp_path / "dask")  # bitwise: same seeds, same numbers
    sa = json.loads((tmp_path / "local" / "summary.json").read_text())
    sb = json.loads((tmp_path / "dask" / "summary.json").read_text())
    assert sa == sb and len(sa) == 4
    assert "| still | 30.0 | reactive | True |" in (tmp_path / "local" / "summary.md").read_text()
    from mpc_needle.plotting.report import make_report
    make_report(tmp_path / "local")
    assert "## Sweep" in (tmp_path / "local" / "report.md").read_text()
    assert (tmp_path / "local" / "report_sweep_errors.png").stat().st_size > 10_000


def test_resume_runs_only_the_missing_trials(tmp_path):
    spec = load_sweep(_spec(tmp_path, SMALL))
    full = run_sweep(spec, tmp_path / "full", workers=1, quiet=True)
    assert full.ran == 4
    # an interrupted sweep: only the first two rows made it to disk
    out = tmp_path / "cut"
    out.mkdir()
    lines = (tmp_path / "full" / "results.csv").read_text().splitlines(keepends=True)
    (out / "results.csv").write_text("".join(lines[:3]) + lines[3][:25])  # killed mid-row
    with pytest.raises(ParameterError, match="resume"):
        run_sweep(spec, out, workers=1, quiet=True)
    again = run_sweep(spec, out, workers=1, resume=True, quiet=True)
    assert again.skipped == 2 and again.ran == 2
    assert _numbers(out) == _numbers(tmp_path / "full")
    assert summarise_rows(read_results(out)) == summarise_rows(read_results(tmp_path / "full"))


def test_a_failing_trial_is_recorded_and_the_others_go_on(tmp_path, monkeypatch):
    import mpc_needle.experiments.targeting as targeting
    real = targeting.run_targeting

    def flaky(settings, functions=None):
        if settings.seed == 1 and settings.rate_hz == 1.0:
            raise FloatingPointError("injected failure")
        return real(settings, functions)

    monkeypatch.setattr(targeting, "run_targeting", flaky)
    run = run_sweep(load_sweep(_spec(tmp_path, SMALL)), tmp_path / "out", workers=1, quiet=True)
    assert run.ran == 4 and run.failed == 1
    with (tmp_path / "out" / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    bad = [r for r in rows if r["status"] == "error"]
    assert len(bad) == 1 and bad[0]["seed"] == "1" and "injected failure" in bad[0]["error"]
    summary = summarise_rows(read_results(tmp_path / "out"))
    one_hz = [s for s in summary if s["rate_hz"] == 1.0][0]
    assert one_hz["trials"] == 2 and one_hz["failed"] == 1 and one_hz["error_mean_mm"] is not None
    assert one_hz["success_rate"] <= 0.5  # the failed trial counts as a miss


def test_a_sweep_may_fix_the_image_tracker(tmp_path):
    from mpc_needle.experiments.sweep_spec import load_sweep

    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "img"\nseeds = 1\n[grid]\nmotion = ["still"]\n[fixed]\ntracker_kind = "images"\n'
                 'target_depth_m = 0.02\n')
    spec = load_sweep(f)
    assert {t.settings.tracker_kind for t in spec.trials()} == {"images"}
