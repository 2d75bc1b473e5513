"""The controller comparison: independent of the number of workers, and its Markdown, JSON and figure outputs."""

import json
from dataclasses import replace

from .helpers import SHORT


def test_comparison_does_not_depend_on_the_number_of_workers():
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    base = ComparisonSettings(seeds=2, motions=("manual",), controllers=("reactive",), ukf=(True,),
                              rates_hz=(30.0,), workers=1, base=replace(SHORT, motion="manual", target_depth_m=0.02))
    one = run_comparison(base)
    two = run_comparison(replace(base, workers=2))
    keys = ("targeting_error_mm", "max_tissue_stretch_mm", "model_tip_error_mm", "final_depth_error_mm")
    assert [[t[k] for k in keys] for t in one.trials] == [[t[k] for k in keys] for t in two.trials]


def test_compare_writes_markdown_and_json(tmp_path, tracking_functions):
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    cs = ComparisonSettings(seeds=1, motions=("still",), controllers=("reactive",), ukf=(True, False),
                            rates_hz=(30.0,), workers=1, base=SHORT)
    res = run_comparison(cs)
    assert len(res.configurations) == 2
    paths = res.save(tmp_path)
    text = paths[0].read_text()
    assert "| still | reactive | on | 30 Hz |" in text and "| still | reactive | off | 30 Hz |" in text
    data = json.loads(paths[1].read_text())
    assert data["configurations"][0]["limits_respected"] is True
    assert paths[2].name == "fig5_still.png" and paths[2].stat().st_size > 10_000
    from mpc_needle.plotting.comparison import plot_fig5
    ax = plot_fig5(res, "still").axes[0]
    assert ax.get_xlabel() == "tip depth (mm)" and len(ax.lines) == 4  # model + measured, two configurations
