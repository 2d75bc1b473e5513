"""Result objects: `save(dir)` then `load` gives back the same result; `plot(ax=...)` draws on the given axes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from matplotlib.figure import Figure

from mpc_needle.experiments.comparison import ComparisonResult, ComparisonSettings, run_comparison
from mpc_needle.experiments.sweep import run_sweep
from mpc_needle.experiments.sweep_results import SweepResult, read_results, summarise_rows
from mpc_needle.experiments.sweep_spec import load_sweep
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_result import TargetingResult
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_result import TrackingResult, load_tracking, save_tracking, summarise
from mpc_needle.experiments.tracking_settings import TrackingSettings

SHORT = TargetingSettings(controller="reactive", motion="manual", seed=1, rate_hz=1.0, target_depth_m=0.02,
                          target_lateral_m=0.002)


def _same_arrays(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_targeting_result_round_trip(tmp_path, tracking_functions):
    r = run_targeting(SHORT, functions=tracking_functions)
    paths = r.save(tmp_path, figures=False)
    back = TargetingResult.load(paths[1])
    assert back.settings == r.settings and back.phantom == r.phantom
    assert back.summary() == r.summary()  # every figure, exactly (JSON round-trips floats)
    _same_arrays(back.series, r.series)
    assert back.qp_status == r.qp_status and back.end_reason == r.end_reason
    assert len(back.cut_paths) == len(r.cut_paths)
    for (t1, p1), (t2, p2) in zip(back.cut_paths, r.cut_paths):
        assert t1 == t2
        np.testing.assert_array_equal(p1, p2)
    assert TargetingResult.find(tmp_path) == [paths[1]]


def test_tracking_results_round_trip(tmp_path, tracking_functions):
    runs = [run_tracking(TrackingSettings(seed=s, insertion_depth_m=0.02, prediction_depth_m=0.005),
                         functions=tracking_functions) for s in (0, 1)]
    save_tracking(runs, tmp_path, figures=False)
    back = load_tracking(tmp_path)
    assert summarise(back) == summarise(runs)
    for a, b in zip(runs, back):
        assert a.settings == b.settings and a.phantom == b.phantom and set(a.runs) == set(b.runs)
        for key in a.runs:
            ra, rb = a.runs[key], b.runs[key]
            for name in ("tips_m", "offsets_m", "position_error_m", "prediction_error_m", "rejected_per_frame"):
                np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=f"{key} {name}")
            assert len(ra.cut_paths_m) == len(rb.cut_paths_m)
        np.testing.assert_array_equal(a.recording.true_tips_m, b.recording.true_tips_m)
        for pa, pb in zip(a.recording.points_m, b.recording.points_m):
            np.testing.assert_array_equal(pa, pb)
    one = tmp_path / "one"
    runs[0].save(one, figures=False)
    assert TrackingResult.load(one).summary() == runs[0].summary()


def test_comparison_result_round_trip(tmp_path):
    res = run_comparison(ComparisonSettings(seeds=1, motions=("still",), controllers=("reactive",), ukf=(True,),
                                            rates_hz=(1.0,), workers=1, base=replace(SHORT, motion="still")))
    res.save(tmp_path, figures=False)
    back = ComparisonResult.load(tmp_path)
    assert back.configurations == res.configurations and back.trials == res.trials
    assert set(back.series) == set(res.series)
    for k in res.series:
        _same_arrays({n: np.asarray(v) for n, v in res.series[k].items()}, back.series[k])
    assert back.comparison_settings().base == res.comparison_settings().base


def test_sweep_result_loads_its_directory(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nname = "s"\nseeds = 1\n[grid]\nmotion = ["still"]\ncontroller = ["reactive"]\n'
                    'rate_hz = [1.0]\n[fixed]\ntarget_depth_m = 0.015\ntarget_lateral_m = 0.001\n')
    run_sweep(load_sweep(spec), tmp_path / "out", workers=1, quiet=True)
    res = SweepResult.load(tmp_path / "out")
    assert res.summary() == summarise_rows(read_results(tmp_path / "out"))
    copy = tmp_path / "copy"
    res.save(copy)
    assert SweepResult.load(copy).summary() == res.summary()


@pytest.mark.parametrize("kind", ["fig5", "paths", "velocity"])
def test_plot_draws_on_the_given_axes(kind, tracking_functions):
    r = run_targeting(replace(SHORT, target_depth_m=0.012), functions=tracking_functions)
    fig = Figure()
    axes = fig.subplots(1, 1 if kind == "fig5" else 2)
    assert r.plot(ax=axes, kind=kind) is fig
    assert all(a.lines for a in np.ravel(axes))  # something was drawn on every axes given
