"""The ``--steps`` language (:func:`parse_steps`), how :func:`run_steps` applies it, and what it records.

The contract is the README's: moves ``insert:D`` (along the shaft), ``shift-x:D``,
``shift-y:D`` (world x / y), ``rotate:DEG`` (about the shaft), applied in
increments of at most 0.5 mm (5°); ``--json`` prints ``depth_m`` and ``tip_m``
every 1 mm of base travel and after each step, ``tip_deflection_m``,
``final_points_m`` every 1 mm of arc length from base to tip,
``inserted_length_m`` and ``free_length_m``; bad input raises an error naming
the field and its allowed range.

The recorded quantities are checked on a symmetric (trocar) tip inserted along
its axis, whose exact shape is the straight line (zero load), so that depths,
tips and cut-path nodes are known by hand; the tolerance, 1e-12 m, covers the
round-off of the solve on 0.1 m coordinates (at most 1.3e-13 m seen here).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mpc_needle import ParameterError, run_steps
from mpc_needle.model.geometry import rot_z
from mpc_needle.model.insertion import InsertionRecord, Step, final_arc_lengths, parse_steps

TOL_M = 1e-12  # solve round-off on 0.1 m coordinates (see the module docstring)

KIND_ALLOWED = "KIND:VALUE with KIND in insert, shift-x, shift-y, rotate"
NUMBER_ALLOWED = "a number after the colon (metres, or degrees for rotate)"
EMPTY_ALLOWED = "comma-separated moves such as insert:0.02,shift-y:0.002"
README_JSON_KEYS = {"depth_m", "tip_m", "tip_deflection_m", "final_points_m", "inserted_length_m", "free_length_m"}


@pytest.fixture
def trocar(make_chiba, chiba):
    """A model whose needle has a symmetric tip: inserted along its axis, it stays exactly straight."""
    def make(**kw):
        return make_chiba(needle=chiba.with_tip("symmetric"), **kw)
    return make


# ------------------------------------------------------------------ parse_steps
def test_parse_steps_reads_every_kind_and_strips_blanks():
    steps = parse_steps(" insert:0.02, shift-y:0.002 ,shift-x:-1e-3,rotate:-90 ")
    assert steps == (Step("insert", 0.02), Step("shift-y", 0.002), Step("shift-x", -0.001), Step("rotate", -90.0))
    assert parse_steps("insert:0.1") == (Step("insert", 0.1),)


@pytest.mark.parametrize("text", ["insert:1", "insert:-1", "shift-x:1.0", "shift-y:-1", "rotate:3600", "rotate:-3600"])
def test_parse_steps_accepts_the_stated_limits(text):
    # the limits the error messages state: |value| <= 1 m, <= 3600 degrees (inclusive)
    (step,) = parse_steps(text)
    assert abs(step.amount) == (3600.0 if step.kind == "rotate" else 1.0)


@pytest.mark.parametrize("text, item, allowed", [
    (None, None, EMPTY_ALLOWED),
    ("", "", EMPTY_ALLOWED),
    ("   ", "   ", EMPTY_ALLOWED),
    ("insert", "insert", KIND_ALLOWED),  # no colon
    ("push:0.01", "push:0.01", KIND_ALLOWED),  # unknown kind
    ("insert:0.01, twist:3", "twist:3", KIND_ALLOWED),  # the item, stripped
    ("insert:0.01,", "", KIND_ALLOWED),  # an empty item
    ("insert:abc", "insert:abc", NUMBER_ALLOWED),
    ("insert:", "insert:", NUMBER_ALLOWED),
    ("insert:0.01:0.02", "insert:0.01:0.02", NUMBER_ALLOWED),  # the kind is fine; its value is not a number
    ("insert:nan", "insert:nan", "a finite number"),
    ("rotate:-inf", "rotate:-inf", "a finite number"),
    ("insert:1.5", "insert:1.5", "|value| <= 1 (m)"),
    ("shift-x:-1.0000001", "shift-x:-1.0000001", "|value| <= 1 (m)"),
    ("shift-y:2", "shift-y:2", "|value| <= 1 (m)"),
    ("rotate:3600.5", "rotate:3600.5", "|value| <= 3600 (degrees)"),
    ("rotate:-4000", "rotate:-4000", "|value| <= 3600 (degrees)"),
])
def test_parse_steps_errors_name_the_field_the_item_and_the_allowed_range(text, item, allowed):
    with pytest.raises(ParameterError) as exc:
        parse_steps(text)
    e = exc.value
    assert (e.field, e.value, e.allowed) == ("steps", item, allowed)
    assert str(e) == f"invalid steps = {item!r}; allowed: {allowed}"  # the one line the CLI prints


def test_run_steps_parses_a_string(trocar):
    with pytest.raises(ParameterError, match="steps"):
        run_steps(trocar(), "insert:2")


# ------------------------------------------------------------------ run_steps: the base moves
def test_moves_act_on_the_base_as_documented(trocar):
    m = trocar()
    p0, R0 = m.position, m.rotation
    run_steps(m, "shift-x:0.001")
    np.testing.assert_allclose(m.position, p0 + [1e-3, 0, 0], rtol=0, atol=1e-15)  # two exact halves of 1 mm
    run_steps(m, "shift-y:-0.002")
    np.testing.assert_allclose(m.position, p0 + [1e-3, -2e-3, 0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(m.rotation, R0)
    run_steps(m, "rotate:90")
    # 18 products of 5° turns about the shaft: rounding ~1e-15 per product
    np.testing.assert_allclose(m.rotation, R0 @ rot_z(math.pi / 2), rtol=0, atol=1e-13)
    np.testing.assert_allclose(m.position, p0 + [1e-3, -2e-3, 0], rtol=0, atol=1e-15)
    run_steps(m, "insert:0.01")  # along the current shaft axis, which is still world +z
    np.testing.assert_allclose(m.position, p0 + [1e-3, -2e-3, 0.01], rtol=0, atol=1e-15)


@pytest.mark.parametrize("text, increments", [
    ("insert:0.0003", [0.0003]),  # below the bound: one update
    ("shift-y:0.0005", [0.0005]),  # exactly the bound: one update
    ("shift-x:-0.002", [-0.0005] * 4),  # an exact multiple of the bound
    ("insert:0.003", [0.0005] * 6),
    ("insert:0.0012", [0.0004] * 3),
    ("rotate:3", [3.0]),
    ("rotate:10", [5.0] * 2),
    ("rotate:-12", [-4.0] * 3),
    ("rotate:90", [5.0] * 18),
])
def test_each_move_is_split_into_the_fewest_equal_increments_within_the_bound(trocar, monkeypatch, text, increments):
    """Increments of at most 0.5 mm (5°): as few as that allows, all equal, ending on the requested pose."""
    m = trocar()
    run_steps(m, "insert:0.01")
    poses = [(m.position, m.rotation)]
    real_update = m.update

    def spy(p, R):
        poses.append((np.array(p, float), np.array(R, float)))
        return real_update(p, R)

    monkeypatch.setattr(m, "update", spy)
    run_steps(m, text)
    assert len(poses) - 1 == len(increments)
    for (pa, Ra), (pb, Rb), inc in zip(poses, poses[1:], increments):
        if text.startswith("rotate"):
            np.testing.assert_array_equal(pa, pb)
            turn = Ra.T @ Rb  # about the base's own z axis
            np.testing.assert_allclose(turn, rot_z(math.radians(inc)), rtol=0, atol=1e-15)
        else:
            np.testing.assert_array_equal(Ra, Rb)
            axis = {"insert": 2, "shift-x": 0, "shift-y": 1}[text.split(":")[0]]
            expected = np.zeros(3)
            expected[axis] = inc
            np.testing.assert_allclose(pb - pa, expected, rtol=0, atol=1e-15)


# ------------------------------------------------------------------ run_steps: the record
def test_straight_insertion_records_every_millimetre_and_the_final_state(trocar):
    m = trocar()
    L = m.needle.length_m
    rec = run_steps(m, "insert:0.003")
    # samples at 0, 1, 2 and 3 mm of base travel; the last 1 mm sample is also the end of the step (once)
    np.testing.assert_allclose(rec.depth_m, [0.0, 1e-3, 2e-3, 3e-3], rtol=0, atol=TOL_M)
    np.testing.assert_allclose(rec.tip_m, [[0, 0, 0], [0, 0, 1e-3], [0, 0, 2e-3], [0, 0, 3e-3]], rtol=0, atol=TOL_M)
    np.testing.assert_allclose(rec.tip_deflection_m, 0.0, rtol=0, atol=TOL_M)
    # needle points every 1 mm of arc length from the base (s = 0) to the tip (s = L = 126 mm): 127 points
    s = np.r_[np.arange(127) * 1e-3]
    assert rec.final_points_m.shape == (127, 3)
    expected = m.position + np.outer(s, [0.0, 0.0, 1.0])  # the straight needle from the base along +z
    np.testing.assert_allclose(rec.final_points_m, expected, rtol=0, atol=TOL_M)
    np.testing.assert_allclose(rec.final_points_m[-1], m.state.tip, rtol=0, atol=TOL_M)
    # rest cut path: nodes every 1 mm on the axis, to the tip's cutting point
    np.testing.assert_allclose(rec.cut_path_m, [[0, 0, 0], [0, 0, 1e-3], [0, 0, 2e-3], [0, 0, 3e-3]], rtol=0,
                               atol=TOL_M)
    assert rec.inserted_length_m == pytest.approx(3e-3, rel=0, abs=TOL_M)
    assert rec.free_length_m == pytest.approx(L - 3e-3, rel=0, abs=TOL_M)
    assert rec.inserted_length_m == m.state.inserted_length_m and rec.free_length_m == m.state.free_length_m


def test_samples_every_millimetre_of_travel_and_after_each_step(trocar):
    rec = run_steps(trocar(), "insert:0.0015,shift-x:0.001,rotate:30,insert:0.001")
    # travel 0, 1 mm | end of insert (1.5) | 2 mm (in the shift), end of shift | end of rotate | 3 mm, end (3.5)
    assert len(rec.depth_m) == len(rec.tip_m) == len(rec.tip_deflection_m) == 8
    np.testing.assert_allclose(rec.depth_m[[0, 1, 2, 6, 7]], [0.0, 1e-3, 1.5e-3, 2e-3, 2.5e-3], rtol=0, atol=TOL_M)
    # the tip deflection is the distance of the tip from the initial axis (world z through the entry point)
    np.testing.assert_allclose(rec.tip_deflection_m, np.hypot(rec.tip_m[:, 0], rec.tip_m[:, 1]), rtol=0, atol=1e-18)
    assert rec.tip_deflection_m[3] > 1e-4  # the shift moved the tip off the axis


def test_depth_and_deflection_are_measured_from_the_entry_point(trocar):
    entry = np.array([0.01, -0.02, 0.005])  # a surface plane z = 5 mm, entered off the world origin
    m = trocar(surface_point=entry)
    rec = run_steps(m, "insert:0.002")
    np.testing.assert_allclose(rec.depth_m, [0.0, 1e-3, 2e-3], rtol=0, atol=TOL_M)
    np.testing.assert_allclose(rec.tip_deflection_m, 0.0, rtol=0, atol=TOL_M)
    np.testing.assert_allclose(rec.tip_m, entry + np.outer([0.0, 1e-3, 2e-3], [0, 0, 1]), rtol=0, atol=TOL_M)


def test_withdrawal_counts_as_travel(trocar):
    rec = run_steps(trocar(), "insert:0.002,insert:-0.0015")
    # travel 1, 2 mm (end of the first step), 3 mm, end of the second step (3.5 mm of travel)
    np.testing.assert_allclose(rec.depth_m, [0.0, 1e-3, 2e-3, 1e-3, 0.5e-3], rtol=0, atol=TOL_M)


# ------------------------------------------------------------------ InsertionRecord.to_json
def test_to_json_has_the_readme_keys_as_plain_json():
    rec = InsertionRecord(depth_m=np.array([0.0, 1e-3]), tip_m=np.array([[0.0, 0.0, 0.0], [0.0, 1e-5, 1e-3]]),
                          tip_deflection_m=np.array([0.0, 1e-5]), final_points_m=np.array([[0.0, 0.0, -0.1]]),
                          cut_path_m=np.zeros((2, 3)), inserted_length_m=1e-3, free_length_m=0.125)
    out = rec.to_json()
    assert set(out) == README_JSON_KEYS  # the cut path is not part of --json
    assert json.loads(json.dumps(out)) == {
        "depth_m": [0.0, 1e-3], "tip_m": [[0.0, 0.0, 0.0], [0.0, 1e-5, 1e-3]], "tip_deflection_m": [0.0, 1e-5],
        "final_points_m": [[0.0, 0.0, -0.1]], "inserted_length_m": 1e-3, "free_length_m": 0.125}


def test_to_json_of_a_run(trocar):
    rec = run_steps(trocar(), "insert:0.002")
    out = json.loads(json.dumps(rec.to_json()))
    assert set(out) == README_JSON_KEYS
    assert len(out["depth_m"]) == len(out["tip_m"]) == len(out["tip_deflection_m"]) == 3
    assert len(out["final_points_m"]) == 127 and all(len(p) == 3 for p in out["final_points_m"])
    assert out["inserted_length_m"] == rec.inserted_length_m and out["free_length_m"] == rec.free_length_m


@pytest.mark.parametrize("length_m, count", [(0.126, 127), (0.1264, 128), (0.1 + 2e-16, 101), (1.001 + 2e-16, 1002),
                                             (1e-3, 2), (1e-4, 2)])
def test_final_arc_lengths_every_mm_then_the_tip_once(length_m, count):
    """Every whole mm below L, then L; a mm point within 1 nm of L (a length a float's width past a mm) is left
    out rather than giving the tip twice.  Exact comparison: the mm points are k * 1e-3 computed by numpy."""
    s = final_arc_lengths(length_m)
    assert len(s) == count and s[0] == 0.0 and s[-1] == length_m
    assert np.all(np.diff(s) > 1e-9)
    np.testing.assert_array_equal(s[:-1], np.arange(count - 1) * 1e-3)
