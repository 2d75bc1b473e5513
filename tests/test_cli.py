"""The command-line contract of ``mpc-needle shape`` and ``fit-kt``, and its errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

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


def test_shape_plot(tmp_path):
    f = tmp_path / "s.png"
    assert main(["shape", "--steps", "insert:0.03", "--plot", str(f)]) == 0
    assert f.stat().st_size > 10_000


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
