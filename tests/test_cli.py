"""The command-line contract of ``mpc-needle shape`` and ``fit-kt``, and its errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.cli import main


def _run(*args):
    return subprocess.run([sys.executable, "-m", "mpc_needle", *args], capture_output=True, text=True, timeout=600)


def test_shape_json_contract(capsys):
    assert main(["shape", "--needle", "chiba-22g", "--tip", "bevel", "--steps",
                 "insert:0.02,shift-y:0.002,insert:0.08", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"depth_m", "tip_m", "tip_deflection_m", "final_points_m", "inserted_length_m",
                        "free_length_m"}
    depth = np.array(out["depth_m"])
    assert len(depth) == len(out["tip_m"]) == len(out["tip_deflection_m"])
    # every 1 mm of base travel (100 mm + 2 mm shift) plus the start, no duplicate samples
    assert 100 <= len(depth) <= 106
    assert depth[-1] == pytest.approx(0.10, abs=1e-9)
    pts = np.array(out["final_points_m"])
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() < 1.001e-3  # every 1 mm of arc
    assert pts[-1] == pytest.approx(out["tip_m"][-1])
    assert out["inserted_length_m"] + out["free_length_m"] == pytest.approx(0.126)


def test_shape_plot_draws_the_run(tmp_path, monkeypatch, make_chiba):
    """``shape --plot``: the figure the command draws holds its run's numbers, and the file is that figure."""
    import matplotlib.image as mpimg

    import mpc_needle.plotting.shape as shape_plots

    drawn, plot_shape = [], shape_plots.plot_shape

    def keep(record, **kw):
        fig = plot_shape(record, **kw)
        drawn.append(fig)
        return fig

    monkeypatch.setattr(shape_plots, "plot_shape", keep)
    f = tmp_path / "s.png"
    assert main(["shape", "--steps", "insert:0.03", "--plot", str(f)]) == 0
    (fig,) = drawn
    # the same run made here (the defaults: chiba-22g, bevel toward +y, gelatin, 1 cm / order 3): the same
    # compiled functions on the same inputs, so the figure's numbers are these to the last bit
    ref = run_steps(make_chiba(), "insert:0.03")
    pts, cut = ref.final_points_m * 1e3, ref.cut_path_m * 1e3  # mm
    assert fig.get_suptitle() == "chiba-22g, bevel tip, K_T = 3203 N/m², steps insert:0.03"
    ax_xz, ax_yz, ax_d = fig.axes
    for ax, c, name in ((ax_xz, 0, "x"), (ax_yz, 1, "y")):
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("z (mm)", f"{name} (mm)")
        needle, path, surface = ax.lines
        np.testing.assert_array_equal(needle.get_xdata(), pts[:, 2])
        np.testing.assert_array_equal(needle.get_ydata(), pts[:, c])
        np.testing.assert_array_equal(path.get_xdata(), cut[:, 2])
        np.testing.assert_array_equal(path.get_ydata(), cut[:, c])
        assert list(surface.get_xdata()) == [0.0, 0.0]  # the surface z = 0, a vertical line
        assert [t.get_text() for t in ax.get_legend().get_texts()] == ["needle chiba-22g", "rest cut path"]
        lo, hi = ax.get_xlim()
        assert lo <= -96.0 and hi >= 30.0  # base at z = 30 - 126 mm, tip at 30 mm: the whole needle is shown
    # the bevel bends the tip toward +y, not x, and the view's limits show it
    assert pts[-1, 0] == 0.0 and 0.1 < pts[-1, 1] <= ax_yz.get_ylim()[1]
    assert (ax_d.get_xlabel(), ax_d.get_ylabel()) == ("tip depth (mm)", "tip deflection from initial axis (mm)")
    (curve,) = ax_d.lines
    np.testing.assert_array_equal(curve.get_xdata(), ref.depth_m * 1e3)
    # deflection = distance from the initial axis, the z axis: |(x, y)| of the recorded tips (to round-off)
    np.testing.assert_allclose(curve.get_ydata(), np.hypot(ref.tip_m[:, 0], ref.tip_m[:, 1]) * 1e3, rtol=0,
                               atol=1e-12)
    assert len(curve.get_xdata()) == 31 and curve.get_xdata()[-1] <= ax_d.get_xlim()[1]  # start + every mm
    # the file is a PNG of that figure: 12 x 4 in at the command's 120 dpi, and not blank (a white image has
    # pixel std 0; this one 0.15)
    img = mpimg.imread(f)
    assert img.shape == (480, 1440, 4) and img[..., :3].std() > 0.05


@pytest.mark.parametrize("args, needle_text", [
    (["--steps", "insert:0.02,wiggle:3"], "steps"),
    (["--steps", "insert:abc"], "steps"),
    (["--steps", ""], "steps"),
    (["--needle", "nope"], "needle"),
    (["--tissue", "nope"], "tissue"),
    (["--kt", "-3"], "--kt"),
    (["--order", "2"], "order"),
    (["--segment-length", "0"], "--segment-length"),
    (["--segment-length", "nan"], "--segment-length"),
    (["--steps", "shift-y:nan"], "steps"),
    (["--kt", "1e12"], "--kt"),
    (["--plot", "/nonexistent-dir/x.png", "--steps", "insert:0.001"], "--plot"),
])
def test_bad_input_clear_error_no_traceback(args, needle_text):
    proc = _run("shape", *args)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert needle_text in proc.stderr
    assert "allowed" in proc.stderr or "must be" in proc.stderr or "invalid choice" in proc.stderr
    assert proc.stdout == ""


def test_bad_needle_and_tissue_files(tmp_path):
    from mpc_needle.model.params import models_dir

    needle = (models_dir() / "needles" / "chiba-22g.toml").read_text()
    bad = tmp_path / "n.toml"
    bad.write_text(needle.replace("inner_diameter_m = 0.48e-3", "inner_diameter_m = 0.9e-3"))
    proc = _run("shape", "--needle", str(bad))
    assert proc.returncode == 2 and "inner_diameter_m" in proc.stderr and "Traceback" not in proc.stderr
    bad.write_text(needle.replace("length_m = 0.126", "length_m = -0.1"))
    proc = _run("shape", "--needle", str(bad))
    assert proc.returncode == 2 and "length_m" in proc.stderr and "> 0" in proc.stderr
    tissue = tmp_path / "t.toml"
    tissue.write_text('[tissue]\nname = "t"\n[[tissue.layers]]\nstiffness_n_per_m2 = 3000.0\nthickness_m = "x"\n'
                      '[[tissue.layers]]\nstiffness_n_per_m2 = 3000.0\n')
    proc = _run("shape", "--tissue", str(tissue))
    assert proc.returncode == 2 and "thickness_m" in proc.stderr and "Traceback" not in proc.stderr


def test_fit_kt_cli_synthetic(capsys):
    assert main(["fit-kt", "--synthetic", "2500", "--noise", "1e-4", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["relative_error"]) < 0.05


def test_codegen_reports(capsys, chiba_functions):
    assert main(["codegen", "--needle", "chiba-22g", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["needle"] == "chiba-22g" and rows[0]["backend"] == "compiled"
    assert rows[0]["built"] is False  # the session fixture built it already


def test_version_is_the_installed_distributions_and_the_changelogs_latest(capsys):
    """``--version`` prints the package's version, which is the installed distribution's (pyproject reads it from
    ``mpc_needle.__version__``) and the newest entry of CHANGELOG.md."""
    import re
    from importlib.metadata import version
    from pathlib import Path

    import mpc_needle

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"mpc-needle {mpc_needle.__version__}"
    assert version("mpc-needle") == mpc_needle.__version__
    changelog = (Path(__file__).resolve().parents[1] / "CHANGELOG.md").read_text()
    assert re.search(r"^## \[?(\d+\.\d+\.\d+)", changelog, re.M)[1] == mpc_needle.__version__


def test_compare_and_soak_defaults_are_their_settings_defaults():
    """The help's defaults are read from the settings classes, not retyped."""
    from mpc_needle.cli import build_parser
    from mpc_needle.experiments.comparison_settings import ComparisonSettings
    from mpc_needle.experiments.soak_settings import SoakSettings

    sub = build_parser().subcommands
    cd, sd = ComparisonSettings(), SoakSettings()
    compare = sub["compare"]
    assert (compare.get_default("seeds"), compare.get_default("first_seed"), compare.get_default("workers")) == \
        (cd.seeds, cd.first_seed, cd.workers)
    assert tuple(float(r) for r in compare.get_default("rates").split(",")) == cd.rates_hz
    assert tuple(compare.get_default("motions").split(",")) == cd.motions
    soak = sub["soak"]
    assert (soak.get_default("duration"), soak.get_default("motion_model")) == (sd.duration_s, sd.motion_model)
    assert f"[{sd.faults.dropout_every_s:g}]" in soak.format_help().replace("\n", " ")
