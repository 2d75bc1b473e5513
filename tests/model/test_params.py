"""Parameter files and validation."""

import math
from pathlib import Path

import pytest

from mpc_needle import Discretisation, ParameterError, TissueParams, available, load_needle, load_tissue
from mpc_needle.model.params import NeedleParams, models_dir


def test_shipped_needles_match_table_1():
    assert {"chiba-22g", "chiba-stylet-26g", "greene-19g"} <= set(available("needles"))
    n = load_needle("chiba-22g")
    assert (n.youngs_modulus_pa, n.outer_diameter_m, n.inner_diameter_m, n.length_m) == (200e9, 0.7e-3, 0.48e-3, 0.126)
    assert n.tip == "bevel" and n.tip_angle_deg == 25.0
    s = load_needle("chiba-stylet-26g")
    assert (s.outer_diameter_m, s.inner_diameter_m, s.length_m) == (0.48e-3, 0.0, 0.146)
    g = load_needle("greene-19g")
    assert (g.outer_diameter_m, g.length_m, g.tip, g.tip_angle_deg) == (0.97e-3, 0.108, "symmetric", 15.0)


def test_second_moment_from_diameters():
    n = load_needle("chiba-22g")
    # I = π (OD⁴ − ID⁴) / 64, exact arithmetic on the file's values
    assert n.second_moment_m4 == pytest.approx(math.pi * (0.7e-3 ** 4 - 0.48e-3 ** 4) / 64, rel=1e-15)
    assert n.bending_stiffness_nm2 == pytest.approx(200e9 * n.second_moment_m4, rel=1e-15)
    assert n.cut_offset_m == 0.35e-3
    assert load_needle("greene-19g").cut_offset_m == 0.0


def test_gelatin_and_layers():
    t = load_tissue("gelatin-phantom")
    assert t.youngs_modulus_pa == 45e3
    assert t.layers[0].stiffness_n_per_m2 == 3203.0 and t.layers[0].stiffness_std_n_per_m2 == 1614.0
    lay = load_tissue("layered-example")
    assert len(lay.layers) == 3
    assert list(lay.stiffness_at([0.0, 0.0029, 0.0031, 0.0179, 0.0181, 1.0])) == [8000, 8000, 1500, 1500, 4000, 4000]


def test_load_from_user_path(tmp_path: Path):
    src = (models_dir() / "needles" / "chiba-22g.toml").read_text()
    p = tmp_path / "mine.toml"
    p.write_text(src.replace('name = "chiba-22g"', 'name = "mine"').replace("0.126", "0.2"))
    n = load_needle(p)
    assert n.name == "mine" and n.length_m == 0.2
    assert load_needle(str(p)).length_m == 0.2


@pytest.mark.parametrize("field, value, match", [
    ("outer_diameter_m", -1e-3, "outer_diameter_m"),
    ("inner_diameter_m", 0.8e-3, "inner_diameter_m"),
    ("length_m", 0.0, "length_m"),
    ("youngs_modulus_pa", float("nan"), "youngs_modulus_pa"),
    ("tip", "round", "tip"),
    ("tip_angle_deg", 95.0, "tip_angle_deg"),
])
def test_bad_needle_values(field, value, match):
    base = dict(name="x", youngs_modulus_pa=200e9, outer_diameter_m=0.7e-3, inner_diameter_m=0.48e-3,
                length_m=0.1, tip="bevel", tip_angle_deg=25.0)
    base[field] = value
    with pytest.raises(ParameterError, match=match) as e:
        NeedleParams(**base)
    assert e.value.field == field and e.value.allowed


def test_unknown_key_and_names(tmp_path: Path):
    p = tmp_path / "bad.toml"
    p.write_text((models_dir() / "needles" / "chiba-22g.toml").read_text() + "colour = 'red'\n")
    with pytest.raises(ParameterError, match="colour"):
        load_needle(p)
    with pytest.raises(ParameterError, match="chiba-22g"):  # the message lists what exists
        load_needle("no-such-needle")
    with pytest.raises(ParameterError, match="gelatin-phantom"):
        load_tissue("no-such-tissue")


@pytest.mark.parametrize("kw, field", [
    ({"order": 2}, "order"), ({"segment_length_m": 0.0}, "segment_length_m"),
    ({"segments": 0}, "segments"), ({"cut_segment_length_m": -1.0}, "cut_segment_length_m"),
])
def test_bad_discretisation(kw, field):
    with pytest.raises(ParameterError) as e:
        Discretisation(**kw)
    assert e.value.field == field


def test_bad_tissue():
    with pytest.raises(ParameterError, match="stiffness"):
        TissueParams.uniform(-5.0)
