"""Lateral tissue stretch (:mod:`mpc_needle.model.tissue_stretch`): needle minus translated rest cut path.

The expected values come from situations whose stretch is known without the
module: a symmetric (trocar) tip inserted along its axis lies exactly on its
straight cut path (zero stretch); translating the tissue by d without
re-solving the needle makes the stretch -d at every depth; translating the base
and the tissue together by d (a rigid motion of the whole problem) makes the
needle the straight one plus d.  Tolerances: 1e-13 m for the solve's round-off
on 0.1 m coordinates (1.1e-14 m seen here); the Jacobian's is stated at its test.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.model.geometry import exp_so3
from mpc_needle.model.tissue_stretch import (
    lateral_stretch,
    max_lateral_stretch,
    station_depths,
    stretch_jacobian,
    stretch_vectors,
)

TOL_M = 1e-13  # solve round-off on 0.1 m coordinates (see the module docstring)
DEPTHS = np.linspace(0.0, 0.045, 10)  # m, along a 5 cm insertion


@pytest.fixture
def trocar(make_chiba, chiba):
    """A model whose needle has a symmetric tip, inserted ``depth`` m along its axis: it stays exactly straight."""
    def make(depth: float):
        m = make_chiba(needle=chiba.with_tip("symmetric"))
        run_steps(m, f"insert:{depth}")
        return m
    return make


def test_nothing_cut_no_stretch(make_chiba):
    m = make_chiba()  # tip on the surface: no cut path yet
    assert m.cut_path.count == 0
    sv = stretch_vectors(m, [0.0, 0.01, 0.02])
    assert sv.shape == (3, 3) and not sv.any()
    assert np.array_equal(lateral_stretch(m, np.array([0.0, 0.01])), [0.0, 0.0])
    assert max_lateral_stretch(m) == 0.0


def test_straight_needle_on_its_cut_path_has_no_stretch(trocar):
    m = trocar(0.05)
    sv = stretch_vectors(m, DEPTHS)
    assert sv.shape == (len(DEPTHS), 3)
    np.testing.assert_allclose(sv, 0.0, rtol=0, atol=TOL_M)
    np.testing.assert_allclose(lateral_stretch(m, DEPTHS), 0.0, rtol=0, atol=TOL_M)
    assert max_lateral_stretch(m) < TOL_M


def test_a_tissue_translation_not_yet_solved_for_is_the_stretch(trocar):
    m = trocar(0.05)
    d = np.array([3e-3, -4e-3, 1e-3])  # lateral part 5 mm (3-4-5), 1 mm along the surface normal
    m.tissue_offset = d  # the rest path moves, the solved needle does not
    np.testing.assert_allclose(stretch_vectors(m, DEPTHS), np.tile(-d, (len(DEPTHS), 1)), rtol=0, atol=TOL_M)
    lat = lateral_stretch(m, DEPTHS)
    assert lat.shape == (len(DEPTHS),)  # one norm per depth, perpendicular to the surface normal only
    np.testing.assert_allclose(lat, 5e-3, rtol=0, atol=TOL_M)
    assert max_lateral_stretch(m) == pytest.approx(5e-3, rel=0, abs=TOL_M)
    assert max_lateral_stretch(m, count=3) == pytest.approx(5e-3, rel=0, abs=TOL_M)


def test_the_stretch_of_a_given_state(trocar):
    m = trocar(0.05)
    d = np.array([3e-3, 4e-3, 0.0])
    moved = m.peek(m.position + d, m.rotation, tissue_offset=d)  # base and tissue moved together: needle + d
    # ... measured against the model's own (unmoved) rest path
    np.testing.assert_allclose(stretch_vectors(m, DEPTHS, moved), np.tile(d, (len(DEPTHS), 1)), rtol=0, atol=TOL_M)
    np.testing.assert_allclose(lateral_stretch(m, DEPTHS, moved), 5e-3, rtol=0, atol=TOL_M)
    np.testing.assert_allclose(lateral_stretch(m, DEPTHS), 0.0, rtol=0, atol=TOL_M)  # default: the model's state


def test_a_single_cut_node(trocar):
    m = trocar(0.0005)  # half a millimetre in: the path is the entry point and the open piece to the tip
    assert m.cut_path.count == 1
    l = np.array([0.0, 2e-4, 4e-4])
    # the straight needle at depth l against the rest path, which is the entry point: (0, 0, l)
    np.testing.assert_allclose(stretch_vectors(m, l), np.outer(l, [0.0, 0.0, 1.0]), rtol=0, atol=TOL_M)
    m.tissue_offset = [0.0, 2e-3, 0.0]
    assert max_lateral_stretch(m) == pytest.approx(2e-3, rel=0, abs=TOL_M)


def test_a_withdrawn_needle_stretches_nothing(make_chiba):
    m = make_chiba()
    run_steps(m, "insert:0.005,insert:-0.01,shift-x:0.002")  # out of the tissue, then 2 mm aside
    assert m.state.inserted_length_m == 0.0 and m.cut_path.count > 0
    assert max_lateral_stretch(m) == 0.0


def test_max_lateral_stretch_samples_20_depths_by_default(make_chiba):
    m = make_chiba()
    run_steps(m, "insert:0.03,rotate:180,insert:0.03")  # the bevel turned: the stretch peaks inside the tissue
    on_20 = lateral_stretch(m, station_depths(m, 20))
    assert 0 < on_20.argmax() < 19  # an interior maximum, so that the number of depths matters
    assert max_lateral_stretch(m) == on_20.max()
    assert max_lateral_stretch(m, count=21) == lateral_stretch(m, station_depths(m, 21)).max() != on_20.max()


def test_depths_are_taken_in_double_precision(make_chiba):
    m = make_chiba()
    run_steps(m, "insert:0.05")
    l32 = np.linspace(0.001, 0.045, 7).astype(np.float32)
    l_list = [float(x) for x in l32]  # the same depths as a list of Python floats
    np.testing.assert_array_equal(stretch_vectors(m, l32), stretch_vectors(m, l_list))


def _central_reference(m, l, h):
    """Central differences of the stretch of :meth:`NeedleModel.peek` at the current pose and tissue translation."""
    p, R = m.position, m.rotation
    out = np.empty((len(l), 3, 6))
    for i in range(6):
        e = np.zeros(3)
        e[i % 3] = h
        if i < 3:
            plus, minus = m.peek(p + e, R), m.peek(p - e, R)
        else:
            plus, minus = m.peek(p, exp_so3(e) @ R), m.peek(p, exp_so3(-e) @ R)
        out[:, :, i] = (stretch_vectors(m, l, plus) - stretch_vectors(m, l, minus)) / (2 * h)
    return out


@pytest.mark.parametrize("tissue_moved", [False, True])
def test_stretch_jacobian_against_central_differences(make_chiba, tissue_moved):
    m = make_chiba()
    run_steps(m, "insert:0.04,shift-x:0.001,insert:0.0007")  # mid-cut: an open piece at the tip
    if tissue_moved:  # the tissue translation changed since the last solve: the Jacobian is of the new one
        m.tissue_offset = [1e-3, -5e-4, 0.0]
    l = np.linspace(0.0, 0.035, 5)
    J = stretch_jacobian(m, l)
    assert J.shape == (5, 3, 6)
    ref = _central_reference(m, l, 1e-6)
    # entries up to 0.29 (translation, m/m) and 0.012 (tilt, m/rad); the forward differences' truncation error,
    # step (1e-7) times the curvature of the stretch in the pose, is 1.3e-7 here: 1e-6 leaves a margin of 7
    np.testing.assert_allclose(J, ref, rtol=0, atol=1e-6)
    assert np.abs(ref[:, :2, :2]).max() > 0.1 and np.abs(ref[:, :2, 3:5]).max() > 1e-2  # columns that matter


def test_the_stretch_at_another_tissue_offset_is_that_of_the_model_moved_there(make_chiba):
    """``tissue_offset=o`` evaluates the stretch (and its Jacobian) of the model as if its tissue were translated
    by o: the reference is the model itself, its offset set to o and solved again (TOL_M; measured: equal)."""
    m = make_chiba()
    run_steps(m, "insert:0.02,shift-y:0.002,insert:0.04")
    m.refresh()
    o = np.array([1.2e-3, -0.7e-3, 0.0])
    l = np.linspace(0.0, 0.05, 7)
    r, J = stretch_vectors(m, l, None, o), stretch_jacobian(m, l, tissue_offset=o)
    unmoved = stretch_vectors(m, l)
    m.tissue_offset = o
    m.refresh()
    assert np.max(np.abs(stretch_vectors(m, l) - r)) < TOL_M
    assert np.max(np.abs(stretch_jacobian(m, l) - J)) < TOL_M
    assert np.max(np.abs(r - unmoved)) > 1e-4  # and it is not the unmoved model's
