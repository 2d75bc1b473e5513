"""Invariants of the insertion mechanics and the paper's scenarios 1-3."""

import math
from functools import lru_cache

import numpy as np
import pytest

from mpc_needle import NeedleModel, TissueParams, load_needle, load_tissue, run_steps
from mpc_needle.model.insertion import SCENARIOS

from .analytic import winkler_partly_embedded
from .reference_insertion import flexural_rigidity, reference_tips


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


NEEDLES = ("chiba-22g", "chiba-stylet-26g", "greene-19g")
BEVEL_NEEDLES = tuple(name for name in NEEDLES if load_needle(name).tip == "bevel")
#: The paper's base shift of scenarios 2 and 3, m, and the depths (m) at which it is made and at which they end.
SHIFT, SHIFT_DEPTH, FINAL_DEPTH = 2e-3, 0.02, 0.10


@lru_cache(maxsize=None)
def _scenario(name: str, tip: str, k: int):
    """The paper's scenario k (1-3) for a shipped needle with the given tip, VM backend, the gelatin phantom."""
    needle = load_needle(name).with_tip(tip)
    rec = run_steps(NeedleModel(needle, load_tissue("gelatin-phantom"), backend="vm"), SCENARIOS[k])
    assert rec.depth_m[-1] == pytest.approx(FINAL_DEPTH, abs=1e-9)
    return rec


@pytest.mark.parametrize("name", NEEDLES)
def test_scenarios_2_and_3_mirror_each_other(name):
    sym = {k: _scenario(name, "symmetric", k) for k in SCENARIOS}
    mirror = np.array([1.0, -1.0, 1.0])
    # symmetric tip: zero load in scenario 1, so the exact minimiser is the straight axis (round-off only)
    assert np.abs(sym[1].final_points_m[:, :2]).max() < 1e-14
    # y -> -y maps scenario 2 onto scenario 3 exactly: the same operations on negated lateral inputs, and IEEE
    # rounding commutes with negation, so they agree bitwise; 1e-15 m (1e-12 of the 3 mm tip shift) leaves room
    # only for a compiler that reorders operations
    assert np.abs(sym[3].final_points_m - sym[2].final_points_m * mirror).max() < 1e-15
    assert np.abs(sym[3].tip_m - sym[2].tip_m * mirror).max() < 1e-15
    assert abs(sym[2].tip_m[-1, 1]) > 0.5e-3  # not a trivially zero response (0.78-3.0 mm)
    if name in BEVEL_NEEDLES:
        bev = {k: _scenario(name, "bevel", k) for k in SCENARIOS}
        # lateral coordinates are linear in (base shift, bevel offset) at a given depth (L_free and the cut-node
        # schedule depend on depth only), so a bevel needle's scenario 2 and 3 are scenario 1 plus and minus the
        # symmetric needle's response to the shift: superposition to round-off of ~6 mm values (2e-16 relative,
        # amplified by the solve's conditioning); measured 5e-18 m, allowed 1e-14 m
        for k in (2, 3):
            superposed = bev[1].final_points_m + (sym[k].final_points_m - sym[1].final_points_m)
            assert np.abs(bev[k].final_points_m - superposed).max() < 1e-14


@pytest.mark.parametrize("name", BEVEL_NEEDLES)
def test_bevel_bends_toward_its_sharp_side_as_a_dense_kkt_insertion(name):
    rec = _scenario(name, "bevel", 1)
    y = rec.tip_m[1:, 1]  # every mm of depth
    assert np.abs(rec.tip_m[:, 0]).max() < 1e-15  # no load along x at all: the decoupled x solve stays zero
    # the bevel starts toward +y (the default): the tip goes toward +y, further at every millimetre
    assert y[0] > 0 and np.all(np.diff(y) > 0)
    model = NeedleModel(load_needle(name), load_tissue("gelatin-phantom"), backend="vm")
    np.testing.assert_array_equal(model.rotation, np.eye(3))  # base frame = world frame at the start
    ref = reference_tips(name, 100)  # tests/model/reference_insertion.py
    # the whole trajectory against the independent insertion (monomials, explicit constraints, dense LU, and its
    # own cut path): two exact solves agree to 1e-12 relative per solve (tests/model/codegen), the base depth of
    # run_steps carries 6e-14 m of accumulated 0.5 mm increments, and 100 chained solves feed each other's cut
    # nodes: measured 9e-14 m; 1e-10 m is 1e-8 of the 6 mm deflection, far below any modelling change (halving
    # the bevel offset changes it by millimetres)
    assert np.abs(rec.tip_m[1:] - ref).max() < 1e-10
    assert ref[-1, 1] > 3e-3  # a deflection of millimetres (6.2-6.3 mm after 10 cm), not round-off


@pytest.mark.parametrize("name", NEEDLES)
def test_lateral_base_shift_pivots_the_tip_the_other_way(name, gelatin):
    """Scenario 2 with a symmetric tip (by superposition, the shift's effect on any tip): a +y shift of the base
    turns the needle about the insertion point, so the tip goes toward -y."""
    needle = load_needle(name).with_tip("symmetric")
    L, K, EI = needle.length_m, float(gelatin.stiffnesses[0]), flexural_rigidity(needle)
    m = NeedleModel(needle, gelatin, backend="vm")
    run_steps(m, f"insert:{SHIFT_DEPTH},shift-y:{SHIFT}")
    a0 = L - SHIFT_DEPTH
    assert m.state.free_length_m == pytest.approx(a0, abs=1e-12)
    # just after the shift: a beam clamped at the base, offset by the shift, free over a0 and on a Winkler
    # foundation over the 2 cm inserted along the (straight) cut path: the exact solution.  1e-3 of the shift is
    # the discretisation's acceptance bound (tests/model/test_analytic_beam.py); measured 4e-9 m
    y0 = winkler_partly_embedded(np.array([L]), SHIFT, a0, SHIFT_DEPTH, EI, K)[0]
    assert m.state.tip[1] == pytest.approx(y0, abs=1e-3 * SHIFT)
    rec = run_steps(m, f"insert:{FINAL_DEPTH - SHIFT_DEPTH}")
    assert rec.depth_m[-1] == pytest.approx(FINAL_DEPTH, abs=1e-9)
    a1 = L - FINAL_DEPTH
    y_end = rec.tip_m[-1, 1]
    # then the tip advances along its own direction.  The free span is clamped at the base (offset +SHIFT, zero
    # slope) and held near the insertion point by the tissue: its slope there lies between the clamped-clamped
    # value (0, tissue resisting any rotation) and the propped-cantilever value -3 SHIFT / (2 a) (tissue resisting
    # only translation), and the inserted part carries that direction to the tip.  Integrating a slope in
    # [-1.5 SHIFT / a, 0] over the insertion, with the free length a going from a0 to a1:
    #     y0 - 1.5 SHIFT ln(a0 / a1)  <=  y_end  <=  y0.
    # (tip slope / (SHIFT / a) measured in [0.03, 1.29] for these needles and K_T from 1000 to 10000 N/m².)
    lever = 1.5 * SHIFT * math.log(a0 / a1)
    assert y0 - lever < y_end < y0
    assert y_end < -0.5e-3  # and the tip ends on the -y side: more than 0.5 mm (two tracking σ), measured 0.78-3.0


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
