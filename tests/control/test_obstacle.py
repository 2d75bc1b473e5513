"""The MPC's obstacle: its settings, the side it passes on, and a plan that keeps the rolled-out tip clear where the
same MPC without the obstacle goes through it."""

import numpy as np
import pytest

from mpc_needle.control.horizon import rollout
from mpc_needle.control.obstacle import Obstacle, choose_side, required_lateral
from mpc_needle.control.predictive import PredictiveController
from mpc_needle.errors import ParameterError
from mpc_needle.model.tissue_stretch import lateral_basis

from ..helpers import ROBOT
from .helpers import TARGET, V0


@pytest.mark.parametrize("kw, field", [(dict(radius_m=0.0), "radius_m"), (dict(clearance_m=-1e-3), "clearance_m"),
                                       (dict(centre_m=(0.0, np.nan, 0.0)), "centre_m")])
def test_bad_obstacles_name_the_field(kw, field):
    args = dict(centre_m=(0.0, 0.0, 0.05), radius_m=1e-3, clearance_m=5e-4) | kw
    with pytest.raises(ParameterError, match=field):
        Obstacle(**args)


def test_required_lateral_distance_is_the_sphere_section():
    # R = 2 mm: at the centre's depth the full R, 1.2 mm above it √(4 − 1.44) = 1.6 mm, beyond R nothing
    np.testing.assert_allclose(required_lateral(2e-3, np.array([0.0, 1.2e-3, -1.2e-3, 3e-3])),
                               [2e-3, 1.6e-3, 1.6e-3, 0.0], rtol=0, atol=1e-15)


def test_the_side_is_the_targets_unless_the_target_is_on_the_centre_line():
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    np.testing.assert_array_equal(choose_side(-3e-3 * x, 2e-3 * y, 2e-3, x), y)  # the target's side
    np.testing.assert_array_equal(choose_side(-3e-3 * x, 1e-4 * y, 2e-3, y), -x)  # target within R/4: nominal's
    np.testing.assert_array_equal(choose_side(0 * x, 0 * y, 2e-3, y), y)  # neither has a side: the fallback


def _closest_lateral(model, ctrl, centre, side):
    """Lateral distance toward ``side`` from the centre of the rolled-out tips whose depth is within R of the
    centre's, minus the distance required there (m; negative: inside the keep-out)."""
    tips, _, _ = rollout(model, ctrl.horizon, ctrl.plan)
    n, Bl = model.surface_normal, lateral_basis(model.surface_normal)
    R = ctrl.obstacle.keep_out_m(0.5 * model.needle.outer_diameter_m)
    gap = (tips - model.surface_point) @ n - (centre - model.surface_point) @ n
    near = np.abs(gap) < R
    lateral = (tips[near] - centre) @ Bl.T @ Bl @ side
    return float(np.min(lateral - required_lateral(R, gap[near])))


def test_the_plan_keeps_the_tip_clear_of_an_obstacle_ahead(inserted):
    """A 0.5 mm vessel 4 mm ahead of the tip (4.2 cm deep), 0.6 mm off its axis toward the target: the plan without
    the obstacle takes the tip 1.4 mm inside the keep-out (measured); with it, three real-time iterations (the
    trust region lets the plan move 1 mm/s, 0.01 rad/s of tilt and 0.3 rad/s of roll per period) bring the
    rolled-out tip to within 0.3 mm of it on the target's side (measured 0.61, 0.33, 0.004 mm inside after one,
    two, three; 1.0, 0.25, 0.17 mm before the look-ahead after every block), and the plan keeps moving out.
    The obstacle is under two horizon steps ahead: a plan that starts later cannot be clear at once.
    """
    st = inserted.state
    d = st.tip_direction / np.linalg.norm(st.tip_direction)
    toward = np.array([1.0, 0.0, 0.0])  # the target (4 mm off-axis in +x) is on this side
    centre = st.tip + 4e-3 * d + 0.6e-3 * toward
    obstacle = Obstacle(tuple(centre), 5e-4, 5e-4)
    free = PredictiveController(ROBOT)
    free.step(inserted, TARGET, V0)
    free.obstacle = obstacle  # only to measure the free plan against the same keep-out
    assert _closest_lateral(inserted, free, centre, toward) < -0.5e-3
    ctrl = PredictiveController(ROBOT, obstacle=obstacle)
    for _ in range(3):  # real-time iterations from nominal insertion (the linearisation moves with the plan)
        assert ctrl.step(inserted, TARGET, V0).status == "solved"
    side = ctrl.qp.term("obstacle").side
    assert side @ toward > 0.8  # the target's side (the target is not exactly along +x from the centre)
    assert _closest_lateral(inserted, ctrl, centre, side) > -0.3e-3


def test_the_look_ahead_after_each_block_matches_finite_differences(inserted):
    """A vessel 12 mm ahead of the tip: the tip axis after each block whose tip stays more than R above it,
    continued to its depth, is a row of the QP (the plan cannot leave the swing round it to the horizon's end;
    here the horizon's last block is within R of the vessel's depth, so its row is not among them).

    - Each row's value at the plan it is linearised along is the rolled-out crossing's, exactly (round-off).
    - Its coefficients, the side-projected crossing's Jacobian in z, against central differences of the rollout
      along z ± ε dz (ε = 0.1, as for the terminal crossing in test_horizon): measured 1.0-11.7 % over draws
      0-9 (relative to the differences' norm over the rows); asserted within 15 %: the propagation is first
      order and the bevel's effect enters through one finite-difference rollout.
    - A row depends on its own block and the ones before it only (exactly zero after), inside the fixed
      sparsity pattern."""
    st = inserted.state
    d = st.tip_direction / np.linalg.norm(st.tip_direction)
    ctrl = PredictiveController(ROBOT, obstacle=Obstacle(tuple(st.tip + 12e-3 * d + 0.6e-3 * np.array([1.0, 0.0, 0.0])),
                                                         5e-4, 5e-4))
    h = ctrl.horizon
    z = ctrl.nominal(inserted)  # a controller without a plan linearises along nominal insertion
    qp, _ = ctrl.build_qp(inserted, TARGET, V0)
    N, B, n = h.steps, len(h.blocks), ctrl._n
    normal = inserted.surface_normal
    Bl = lateral_basis(normal)
    side = ctrl.qp.term("obstacle").side @ Bl.T @ Bl
    centre = ctrl._obstacle_depth(inserted, inserted.tissue_offset, None, None)[0]  # moved with the tissue
    R = ctrl.obstacle.keep_out_m(0.5 * inserted.needle.outer_diameter_m, ctrl.settings.obstacle_margin_m)
    tips, dirs, _ = rollout(inserted, h, z)
    above = [b for b, k in enumerate(h.block_ends) if normal @ (centre - tips[k]) > R]
    r = ctrl.qp.rows("obstacle").start + N
    rows = qp.A[r: r + B, :n]
    assert [b for b in range(B) if np.any(rows[b])] == above and 1 < len(above) < B
    assert ctrl.qp.fits_pattern(qp.A)
    for b in above:
        assert np.all(rows[b, 6 * (b + 1):] == 0.0)

    def crossing(zz, k):
        tips, dirs, _ = rollout(inserted, h, zz)
        lam = float(normal @ (centre - tips[k])) / float(normal @ dirs[k])
        return side @ (tips[k] + lam * dirs[k] - centre)

    ends = h.block_ends[above]
    np.testing.assert_allclose(qp.lower[r + np.array(above)] - rows[above] @ z, [R - crossing(z, k) for k in ends],
                               rtol=0, atol=1e-12)
    eps = 0.1
    for draw in range(10):
        du = np.random.default_rng(draw).normal(size=n) * np.tile([2e-4, 2e-4, 2e-4, 0.02, 0.02, 0.1], B)
        fd = np.array([crossing(z + eps * du, k) - crossing(z - eps * du, k) for k in ends]) / (2 * eps)
        assert np.linalg.norm(rows[above] @ du - fd) < 0.15 * np.linalg.norm(fd)


def test_past_the_obstacle_only_the_shaft_rows_are_filled(inserted):
    """A vessel 5 mm above the tip, 2.5 mm beside the shaft: the tip is past it, so there is no look-ahead and
    no tip row; the shaft at the vessel's depth after each block is (B rows, each on its own block and those
    before it), inside the fixed sparsity pattern."""
    st = inserted.state
    d = st.tip_direction / np.linalg.norm(st.tip_direction)
    ctrl = PredictiveController(ROBOT, obstacle=Obstacle(tuple(st.tip - 5e-3 * d + 2.5e-3 * np.array([1.0, 0.0, 0.0])),
                                                         5e-4, 5e-4))
    qp, _ = ctrl.build_qp(inserted, TARGET, V0)
    N, B, n = ctrl.horizon.steps, len(ctrl.horizon.blocks), ctrl._n
    r = ctrl.qp.rows("obstacle").start
    assert not np.any(qp.A[r: r + N + B, :n])  # tip rows and look-ahead rows
    shaft = qp.A[r + N + B: r + N + 2 * B, :n]
    assert all(np.any(shaft[b, : 6 * (b + 1)]) and not np.any(shaft[b, 6 * (b + 1):]) for b in range(B))
    assert np.all(np.isfinite(qp.lower[r + N + B: r + N + 2 * B])) and ctrl.qp.fits_pattern(qp.A)
