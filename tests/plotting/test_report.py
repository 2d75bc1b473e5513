"""``report`` from saved results, and the insertion animation (checked via matplotlib objects and the file)."""

from dataclasses import replace

import pytest

from mpc_needle.cli import main
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.plotting.distributions import plot_error_distribution
from mpc_needle.plotting.report import make_report

SHORT = replace(TargetingSettings(controller="reactive", motion="manual", seed=1), target_depth_m=0.02,
                target_lateral_m=0.002)


@pytest.fixture(scope="module")
def short_run(tracking_functions):
    return run_targeting(SHORT, functions=tracking_functions)


def test_report_from_target_and_compare_results(tmp_path, short_run):
    short_run.save(tmp_path)
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    res = run_comparison(ComparisonSettings(seeds=2, motions=("still",), controllers=("reactive",), ukf=(True,),
                                            rates_hz=(30.0,), workers=1, base=replace(SHORT, motion="still")),
                         quiet=True)
    res.save(tmp_path)
    written = make_report(tmp_path)
    text = (tmp_path / "report.md").read_text()
    assert "## Targeting runs" in text and "## Controller comparison" in text
    assert "target-reactive-ukf-30hz-manual-seed1-fig5.png" in text
    assert (tmp_path / "report_compare_errors.png") in written
    assert main(["report", str(tmp_path / "nothing-here")]) == 2


def test_error_distribution_plot_is_labelled():
    fig = plot_error_distribution({"a": [0.1, 0.3, 0.2], "b": [1.2, 0.9]})
    ax = fig.axes[0]
    assert ax.get_ylabel() == "targeting error (mm)" and ax.get_xlabel() == "configuration"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["a", "b"]


def test_animation_writes_a_gif(tmp_path, short_run):
    from PIL import Image

    from mpc_needle.plotting.targeting import animate_targeting
    path = animate_targeting(short_run, str(tmp_path / "a.gif"), every=60)
    with Image.open(path) as im:
        assert im.n_frames == len(range(0, len(short_run.series["times_s"]), 60)) + 1


def test_breathing_following_plots_the_four_positions(short_run):
    """One panel per run, four lines each (tissue, target, tip, base) over the run's times, in mm: the tissue's
    translation and the target start at 0 (to round-off: the first relative to its own start, the second to the
    target's start, its origin), and the tip's line ends at the target's line plus the run's lateral error at most."""
    import numpy as np

    from mpc_needle.errors import ParameterError
    from mpc_needle.plotting.targeting import plot_breathing_following

    fig = plot_breathing_following([short_run, short_run])
    assert len(fig.axes) == 2
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["tissue at the tip", "target", "tip", "base"]
    t = short_run.series["times_s"]
    for ln in lines:
        np.testing.assert_allclose(ln.get_xdata(), t)
    assert abs(lines[0].get_ydata()[0]) < 1e-9 and abs(lines[1].get_ydata()[0]) < 1e-9
    # the projection of the tip-to-target vector is at most its length: the 3-D end error, plus the depth error
    gap = abs(lines[2].get_ydata()[-1] - lines[1].get_ydata()[-1])
    end = short_run.series["true_tips_m"][-1] - short_run.series["true_targets_m"][-1]
    assert gap <= 1e3 * np.linalg.norm(end) + 1e-9
    assert "true_targets_m" in short_run.series and short_run.series["true_targets_m"].shape == (len(t), 3)
    with pytest.raises(ParameterError, match="results"):
        plot_breathing_following([])
