"""Invariants of the insertion mechanics and the paper's scenarios 1-3."""

import numpy as np
import pytest

from mpc_needle import NeedleModel, TissueParams, load_needle, load_tissue, run_steps
from mpc_needle.model.insertion import SCENARIOS


def _points(m):
    return m.points(np.linspace(0.0, m.needle.length_m, 200))


def test_symmetric_straight_insertion_stays_straight(make_chiba, chiba):
    m = make_chiba(needle=chiba.with_tip("symmetric"))
    run_steps(m, "insert:0.1")
    pts = _points(m)
    # zero load: the exact minimiser is the straight line (round-off only, metres)
    assert np.abs(pts[:, :2]).max() < 1e-14
    assert np.abs(m.cut_path.points[:, :2]).max() < 1e-14


def test_bevel_mirror_symmetry(make_chiba):
    a, b = make_chiba(bevel_direction="+y"), make_chiba(bevel_direction="-y")
    steps = "insert:0.05,shift-x:0.001,insert:0.03"
    ra, rb = run_steps(a, steps), run_steps(b, steps)
    mirror = np.array([1.0, -1.0, 1.0])
    # y -> -y maps one problem onto the other exactly; same code path, round-off only
    assert np.abs(ra.final_points_m - rb.final_points_m * mirror).max() < 1e-12
    assert ra.tip_m[-1, 1] > 1e-3  # bends toward its sharp side (+y)
    c = make_chiba(bevel_direction="+x")
    rc = run_steps(c, "insert:0.05")
    ra2 = run_steps(make_chiba(bevel_direction="+y"), "insert:0.05")
    swap = ra2.final_points_m[:, [1, 0, 2]]  # +x bevel is the +y one rotated by 90° about z
    assert np.abs(rc.final_points_m - swap).max() < 1e-12


def test_rotation_180_reverses_bending(make_chiba):
    ref = run_steps(make_chiba(), "insert:0.08")
    rot = run_steps(make_chiba(), "insert:0.03,rotate:180,insert:0.05")
    y_ref = ref.tip_m[:, 1]
    y_rot = rot.tip_m[:, 1]
    i30 = np.argmin(np.abs(rot.depth_m - 0.03))
    # before the turn the tip goes toward +y; after it, its lateral velocity reverses
    assert y_rot[i30] > 0
    slope_before = np.polyfit(rot.depth_m[i30 - 10:i30], y_rot[i30 - 10:i30], 1)[0]
    slope_after = np.polyfit(rot.depth_m[-10:], y_rot[-10:], 1)[0]
    assert slope_before > 0 > slope_after
    assert y_rot[-1] < y_ref[-1] - 2e-3  # strongly different from the unturned insertion


def test_withdrawal_then_reinsertion_keeps_cut_path(make_chiba):
    m = make_chiba()
    run_steps(m, "insert:0.0634")
    l0, P0 = m.cut_path_points()
    tip0 = m.state.tip.copy()
    run_steps(m, "insert:-0.02")
    l1, P1 = m.cut_path_points()
    run_steps(m, "insert:0.02")
    l2, P2 = m.cut_path_points()
    # the path is only appended to: identical nodes (bitwise) after withdrawing and coming back
    assert np.array_equal(l0, l1) and np.array_equal(P0, P1)
    assert np.array_equal(l0, l2) and np.array_equal(P0, P2)
    # back at the same pose with the same cut path: same shape.  Not bitwise: while cutting,
    # the last piece of path has its own exact Gauss rule; afterwards the regular rule
    # integrates across the polyline's last kink (measured 2.5e-9 m).  10 nm is far below
    # anything measurable and far above round-off.
    assert np.abs(m.state.tip - tip0).max() < 1e-8
    run_steps(m, "insert:0.005")  # further insertion extends it beyond
    l3, _ = m.cut_path_points()
    assert l3[-1] > l0[-1] + 0.004


@pytest.mark.parametrize("name", ["chiba-22g", "chiba-stylet-26g", "greene-19g"])
def test_scenarios_lateral_shift_changes_deflection(name, gelatin):
    needle = load_needle(name)
    tips = {}
    for k, steps in SCENARIOS.items():
        m = NeedleModel(needle, gelatin, backend="vm")
        rec = run_steps(m, steps)
        assert rec.depth_m[-1] == pytest.approx(0.10, abs=1e-4)
        tips[k] = rec.tip_m[-1]
    y1, y2, y3 = tips[1][1], tips[2][1], tips[3][1]
    # shifting the base +y pivots the needle about the insertion point: the tip moves toward -y;
    # -y shift the other way.  "Strongly": more than 0.5 mm (a quarter of the 2 mm base shift,
    # twice the 0.25 mm tracking accuracy of the paper) either way; measured 0.78-3.0 mm.
    assert y2 < y1 - 5e-4
    assert y3 > y1 + 5e-4
    if needle.tip == "symmetric":
        assert abs(y1) < 1e-12 and y2 == pytest.approx(-y3, rel=1e-9)  # mirror images


def test_layers_change_the_shape(make_chiba, chiba):
    soft = run_steps(make_chiba(tissue=TissueParams.uniform(1500.0)), "insert:0.08")
    layered = run_steps(make_chiba(tissue=load_tissue("layered-example")), "insert:0.08")
    stiff = run_steps(make_chiba(tissue=TissueParams.uniform(4000.0)), "insert:0.08")
    assert len({round(r.tip_m[-1, 1], 9) for r in (soft, layered, stiff)}) == 3


def test_insertion_geometry(make_chiba):
    m = make_chiba()
    run_steps(m, "insert:0.05")
    st = m.state
    # base moved 5 cm along z from (0, 0, -L): L_free = distance from base to z = 0 along the axis
    assert st.free_length_m == pytest.approx(m.needle.length_m - 0.05, abs=1e-12)
    assert st.inserted_length_m == pytest.approx(0.05, abs=1e-12)
    # cut-path nodes every h_T = 1 mm
    assert np.allclose(np.diff(m.cut_path.l), 1e-3, atol=1e-12)


def test_bad_pose_inputs(make_chiba):
    from mpc_needle import ParameterError

    m = make_chiba()
    p, R = m.initial_pose()
    with pytest.raises(ParameterError, match="base_position"):
        m.update([np.nan, 0, 0], R)
    with pytest.raises(ParameterError, match="base_rotation"):
        m.update(p, 2 * R)
    with pytest.raises(ParameterError, match="base_position"):
        m.update(p + [0, 0, 0.2], R)  # base below the surface
    with pytest.raises(ParameterError, match="base_rotation"):
        m.update(p, np.diag([1.0, -1.0, -1.0]))  # shaft pointing out of the tissue
