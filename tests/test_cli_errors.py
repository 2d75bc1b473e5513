"""Library errors name library fields; the CLI reports them under the option that set them."""

from __future__ import annotations

import pytest

from mpc_needle.cli import main
from mpc_needle.errors import ParameterError
from mpc_needle.experiments.targeting_settings import TargetingSettings


def test_the_library_names_its_own_field():
    with pytest.raises(ParameterError) as e:
        TargetingSettings(rate_hz=7.0)
    assert e.value.field == "rate_hz" and "30 Hz" in e.value.allowed


@pytest.mark.parametrize("argv, flag", [
    (["target", "--rate", "7"], "--rate"),
    (["track", "--rates", "7"], "--rates"),
    (["track", "--depth", "0.5"], "--depth"),
    (["shape", "--bevel-dir", "-y", "--order", "9", "--steps", "insert:0.001"], "--order"),
    (["soak", "--duration", "5"], "--duration"),
])
def test_the_cli_reports_the_option(argv, flag, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"invalid {flag} = " in err and "Traceback" not in err


def test_an_existing_sweep_output_is_reported_as_the_out_option(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.csv").write_text("trial_id\n")
    assert main(["sweep", "sims/sweep-smoke.toml", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "invalid --out = " in err and "--resume" not in err.split("allowed:")[0]


def test_errors_about_a_file_keep_the_file_and_its_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nrate_hz = 7.0\n")
    assert main(["target", "--scenario", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "scenario.rate_hz" in err
