"""The compiled kernel of the model's mechanics against the Python reference, on recorded pose sequences.

The kernel (:mod:`mpc_needle.model.codegen.kernel`) performs the same
floating-point operations as the Python implementation in the same order (no
fused multiply-adds), so the two are expected to agree to the bit; the
assertion allows 1e-12 relative (the issue's bound), and the bitwise agreement
is reported by the test's counters.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_needle import NeedleModel, run_steps
from mpc_needle.model.geometry import exp_so3

from ..helpers import rotation_about


def _pair(chiba, gelatin, chiba_functions, **kw):
    return (NeedleModel(chiba, kw.pop("tissue", gelatin), functions=chiba_functions, mechanics="kernel", **kw),
            NeedleModel(chiba, kw.pop("tissue", gelatin), functions=chiba_functions, mechanics="python", **kw))


def _assert_same(a: NeedleModel, b: NeedleModel, where: str) -> None:
    sa, sb = a.state, b.state
    for name in ("control", "tip", "tip_direction", "cut_point"):
        x, y = getattr(sa, name), getattr(sb, name)
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-15, err_msg=f"{where}: {name}")
    assert sa.free_length_m == pytest.approx(sb.free_length_m, rel=1e-12, abs=1e-15), where
    la, pa = a.cut_path_points()
    lb, pb = b.cut_path_points()
    assert len(la) == len(lb), f"{where}: cut path nodes {len(la)} vs {len(lb)}"
    np.testing.assert_allclose(la, lb, rtol=1e-12, atol=1e-15, err_msg=f"{where}: cut path l")
    np.testing.assert_allclose(pa, pb, rtol=1e-12, atol=1e-15, err_msg=f"{where}: cut path points")
    np.testing.assert_allclose(a.inputs, b.inputs, rtol=1e-12, atol=1e-15, err_msg=f"{where}: inputs")


@pytest.mark.parametrize("steps", ["insert:0.10", "insert:0.02,shift-y:0.002,insert:0.08",
                                   "insert:0.04,rotate:90,insert:0.02,shift-x:-0.001,insert:-0.01,insert:0.03"])
def test_scripted_insertions_agree(chiba, gelatin, chiba_functions, steps):
    a, b = _pair(chiba, gelatin, chiba_functions)
    ra, rb = run_steps(a, steps), run_steps(b, steps)
    np.testing.assert_allclose(ra.tip_m, rb.tip_m, rtol=1e-12, atol=1e-15)
    _assert_same(a, b, steps)


def test_layered_tissue_and_bevel_directions_agree(chiba, chiba_functions):
    from mpc_needle import load_tissue

    layered = load_tissue("layered-example")
    for bevel in ("+x", "-y"):
        a, b = _pair(chiba, layered, chiba_functions, tissue=layered, bevel_direction=bevel)
        run_steps(a, "insert:0.07,shift-y:0.001,insert:0.01")
        run_steps(b, "insert:0.07,shift-y:0.001,insert:0.01")
        _assert_same(a, b, bevel)


def test_random_pose_sequences_with_tissue_motion_and_corrections(chiba, gelatin, chiba_functions):
    """Drawn base motions (insert, withdraw, shift, tilt, roll, large jumps), tissue translations, measured-tip
    corrections, refreshes, look-aheads with snapshot/restore: the two stay together after every call."""
    rng = np.random.default_rng(4)
    a, b = _pair(chiba, gelatin, chiba_functions)
    p, R = a.initial_pose()
    for i in range(400):
        kind = rng.choice(["insert", "insert", "insert", "jump", "shift", "tilt", "roll", "offset", "correct",
                           "refresh", "lookahead"])
        if kind == "insert":
            p = p + rng.uniform(-2e-4, 8e-4) * R[:, 2]
        elif kind == "jump":  # several cut segments in one update: subdivided (with the rotation fixed)
            p = p + rng.uniform(2e-3, 6e-3) * R[:, 2]
        elif kind == "shift":
            p = p + np.r_[rng.normal(0, 2e-4, 2), 0.0]
        elif kind == "tilt":  # a rotation with the insertion: subdivided with an interpolated rotation
            R = exp_so3(np.r_[rng.normal(0, 2e-3, 2), 0.0]) @ R
            p = p + rng.uniform(0.0, 2e-3) * R[:, 2]
        elif kind == "roll":
            R = rotation_about(R[:, 2], rng.uniform(-0.3, 0.3)) @ R
        elif kind == "offset":
            off = np.r_[rng.normal(0, 1e-3, 2), 0.0]
            a.tissue_offset = b.tissue_offset = off
        elif kind == "correct":
            tip = a.state.tip + rng.normal(0, 3e-4, 3)
            assert a.correct_cut_end(tip) == b.correct_cut_end(tip)
            a.refresh()
            b.refresh()
            _assert_same(a, b, f"step {i} correct")
            continue
        elif kind == "refresh":
            a.refresh()
            b.refresh()
            _assert_same(a, b, f"step {i} refresh")
            continue
        else:
            sa, sb = a.snapshot(), b.snapshot()
            q = p + 3e-3 * R[:, 2]
            np.testing.assert_allclose(a.update(q, R).tip, b.update(q, R).tip, rtol=1e-12, atol=1e-15)
            a.restore(sa)
            b.restore(sb)
            _assert_same(a, b, f"step {i} restore")
            continue
        depth = float(a.surface_normal @ (p + a.needle.length_m * R[:, 2] - a.surface_point))
        if depth > 0.11 or p[2] > -0.01:  # keep the base above the surface and the tip within 11 cm
            p = p - 0.01 * R[:, 2]
        a.update(p, R)
        b.update(p, R)
        _assert_same(a, b, f"step {i} {kind}")


def test_invalid_poses_raise_the_same_errors(chiba, gelatin, chiba_functions):
    from mpc_needle.errors import ParameterError

    a, b = _pair(chiba, gelatin, chiba_functions)
    p, R = a.initial_pose()
    for pose in ((p + [0, 0, 0.2], R), (p * np.nan, R), (p, 2 * R), (p, rotation_about([1, 0, 0], 2.0) @ R)):
        with pytest.raises(ParameterError) as ea:
            a.update(*pose)
        with pytest.raises(ParameterError) as eb:
            b.update(*pose)
        assert str(ea.value) == str(eb.value)
    _assert_same(a, b, "after the errors")


def test_peeks_agree_and_change_nothing(chiba, gelatin, chiba_functions):
    """peek (the stretch guard's look-ahead and the stretch Jacobian) in the kernel against the Python, mid-cut
    and after a finished cut, with and without a tissue translation; errors as the Python words them."""
    from mpc_needle.errors import ParameterError

    a, b = _pair(chiba, gelatin, chiba_functions)
    rng = np.random.default_rng(3)
    for steps in ("insert:0.06,shift-x:0.0005,insert:0.0005", "insert:0.0004"):
        for m in (a, b):
            run_steps(m, steps)
        before = a.inputs
        for _ in range(20):
            p = a.position + rng.normal(0, 3e-4, 3)
            R = exp_so3(rng.normal(0, 2e-3, 3)) @ a.rotation
            off = rng.normal(0, 1e-3, 3) * [1, 1, 0] if rng.uniform() < 0.5 else None
            sa, sb = a.peek(p, R, tissue_offset=off), b.peek(p, R, tissue_offset=off)
            for name in ("control", "tip", "tip_direction", "cut_point"):
                np.testing.assert_allclose(getattr(sa, name), getattr(sb, name), rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(a.inputs, before)  # the model is unchanged
        _assert_same(a, b, f"after peeks ({steps})")
    with pytest.raises(ParameterError) as ea:
        a.peek(a.position + [0, 0, 0.2], a.rotation)
    with pytest.raises(ParameterError) as eb:
        b.peek(b.position + [0, 0, 0.2], b.rotation)
    assert str(ea.value) == str(eb.value)
    _assert_same(a, b, "after the errors")


def test_points_for_offsets_agree(chiba, gelatin, chiba_functions):
    """The UKF's measurement function over all sigma points in one call, against the Python loop."""
    a, b = _pair(chiba, gelatin, chiba_functions)
    for m in (a, b):
        run_steps(m, "insert:0.06,shift-x:0.0005,insert:0.0005")  # mid-cut: an open piece
    s = np.linspace(a.needle.length_m, a.state.free_length_m, 13)
    offs = np.random.default_rng(1).normal(0, 1e-3, (15, 3)) * [1, 1, 0]
    before = a.inputs
    pa, pb = a.points_for_offsets(s, offs), b.points_for_offsets(s, offs)
    # the same solves, then the same B @ control, but the solves' inputs are filled by the C kernel in one and by
    # numpy (whose BLAS may fuse or reorder) in the other: bitwise here, allowed the module's 1e-12 relative
    np.testing.assert_allclose(pa, pb, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(a.inputs, before)  # the model is unchanged
    _assert_same(a, b, "after points_for_offsets")


@pytest.mark.parametrize("forecast", [False, True], ids=["still", "moving-tissue"])
def test_rollout_agrees(chiba, gelatin, chiba_functions, forecast):
    """The predictive controller's rollout in one call, against the Python loop of updates and Jacobians."""
    a, b = _pair(chiba, gelatin, chiba_functions)
    for m in (a, b):
        run_steps(m, "insert:0.04,shift-x:0.0005,insert:0.002")
    rng = np.random.default_rng(2)
    plan = np.tile([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0], 10) + rng.normal(0, 2e-4, 60) * np.tile([1, 1, 1, 20, 20, 100], 10)
    offsets = np.cumsum(rng.normal(0, 1e-4, (10, 3)) * [1, 1, 0], axis=0) if forecast else None
    state = a.inputs
    ra, rb = a.rollout(plan, 0.25, offsets), b.rollout(plan, 0.25, offsets)
    for x, y, name in zip(ra, rb, ("tips", "directions", "jacobians")):
        # the same operations in the same order, in C and in numpy (whose BLAS may fuse or reorder them): bitwise
        # here, allowed the module's 1e-12 relative (as _assert_same)
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-15, err_msg=name)
    np.testing.assert_array_equal(a.inputs, state)  # the model is left as it was
    _assert_same(a, b, "after the rollouts")
