"""Model operations the tracking cases use: batched measurement function, refresh, snapshot/restore,
and the measured-tip correction of the cut-path end (case 3)."""

import numpy as np
import pytest

from mpc_needle import run_steps


def inserted_model(make_chiba, depth=0.05):
    model = make_chiba()
    run_steps(model, f"insert:{depth}")
    return model


def test_points_for_offsets_matches_points_at(make_chiba):
    model = inserted_model(make_chiba)
    arcs = np.linspace(model.state.free_length_m, model.needle.length_m, 7)
    offs = np.array([[0.0, 0.0, 0.0], [1e-3, -2e-3, 0.0], [-3e-3, 5e-4, 0.0]])
    batch = model.points_for_offsets(arcs, offs)
    before = model.inputs
    for i, off in enumerate(offs):
        # same solve, same arithmetic up to the evaluation order of B @ C vs the basis sum
        np.testing.assert_allclose(batch[i], model.points_at(arcs, tissue_offset=off), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(model.inputs, before)  # the model did not change
    # a translation along the surface normal changes L_free: handled by the full path
    z_off = model.points_for_offsets(arcs, [[0.0, 0.0, 1e-3]])[0]
    np.testing.assert_allclose(z_off, model.points_at(arcs, tissue_offset=[0.0, 0.0, 1e-3]), atol=1e-15)


def test_refresh_equals_peek_and_keeps_the_cut_path(make_chiba):
    model = inserted_model(make_chiba)
    p, R = model.position, model.rotation
    model.update(p + 3e-4 * R[:, 2], R)  # advancing: the open piece is in use
    nodes = model.cut_path.count
    off = np.array([1.5e-3, -1e-3, 0.0])
    expected = model.peek(tissue_offset=off)
    model.tissue_offset = off
    got = model.refresh()
    # refresh runs in the compiled kernel, peek in Python (numpy): the same operations, bitwise here, but BLAS may
    # fuse or reorder them elsewhere; the kernel's bound against the Python reference, 1e-12 relative
    # (tests/model/test_kernel.py)
    np.testing.assert_allclose(got.control, expected.control, rtol=1e-12, atol=1e-15)
    assert model.cut_path.count == nodes


def test_snapshot_restore_reproduces_the_future_bitwise(make_chiba):
    model = inserted_model(make_chiba)
    p, R = model.position, model.rotation
    snap = model.snapshot()
    first = model.update(p + 0.01 * R[:, 2], R).control.copy()
    model.restore(snap)
    np.testing.assert_array_equal(model.state.control, snap.state.control)
    again = model.update(p + 0.01 * R[:, 2], R).control
    np.testing.assert_array_equal(first, again)


def test_correct_cut_end_moves_the_end_to_the_measured_tip(make_chiba):
    model = make_chiba()
    assert not model.correct_cut_end(model.state.tip)  # not in the tissue yet
    run_steps(model, "insert:0.04")
    R = model.rotation
    measured = model.state.tip + np.array([2e-3, -1e-3, 0.0])
    before = np.linalg.norm(model.state.tip - measured)
    assert model.correct_cut_end(measured)
    l, P = model.cut_path_points()
    bevel = R @ (model.needle.cut_offset_m * np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(P[-1], measured + bevel, atol=1e-15)
    assert l[-1] == pytest.approx(model.state.inserted_length_m, abs=1e-12)
    # the piece since the previous corrected node (here the entry point) is the straight chord
    chord = P[0] + (l - l[0])[:, None] / (l[-1] - l[0]) * (P[-1] - P[0])
    np.testing.assert_allclose(P, chord, atol=1e-15)
    after = np.linalg.norm(model.refresh().tip - measured)
    assert after < before  # the corrected path pulls the tip toward the measurement
    # nodes stay at least h_T apart however often the end is corrected (no noisy micro-segments)
    for _ in range(12):
        p = model.position
        model.update(p + 1.7e-4 * R[:, 2], R)
        model.correct_cut_end(model.state.tip + np.array([2e-3, -1e-3, 0.0]))
    l, _ = model.cut_path_points()
    assert np.diff(l).min() >= model.discretisation.cut_segment_length_m - 1e-12


def test_correct_cut_end_is_a_no_op_after_withdrawal(make_chiba):
    model = inserted_model(make_chiba, 0.03)
    R = model.rotation
    model.update(model.position - 5e-3 * R[:, 2], R)
    l, P = model.cut_path_points()
    assert not model.correct_cut_end(model.state.tip + 1e-3)
    l2, P2 = model.cut_path_points()
    np.testing.assert_array_equal(P, P2)
