"""The MPC: its QP against an independent KKT solve, safe fallback from an infeasible QP, the linearised
tip (bevel roll included) against a perturbed rollout, and the constraint matrix's fixed sparsity pattern."""

from dataclasses import replace

import numpy as np
import osqp
import pytest
import scipy.sparse as sps

from mpc_needle.control.horizon import rollout
from mpc_needle.control.obstacle import Obstacle
from mpc_needle.control.predictive import PredictiveController, PredictiveSettings
from mpc_needle.control.reactive import ReactiveController
from mpc_needle.model.robot_params import RobotParams, load_robot

from .helpers import TARGET


def _kkt_solve(qp, x_ref, tol=1e-7):
    """Independent solve: equality-constrained KKT system on the active set found at x_ref."""
    Ax = qp.A @ x_ref
    at_lo = np.isfinite(qp.lower) & (Ax - qp.lower < tol)
    at_hi = np.isfinite(qp.upper) & (qp.upper - Ax < tol)
    act = at_lo | at_hi
    A_act = qp.A[act]
    b_act = np.where(at_lo, qp.lower, qp.upper)[act]
    upper = at_hi[act]
    # drop dependent active rows (e.g. a velocity bound and an acceleration bound both tight)
    rank_rows = []
    for i in range(len(A_act)):
        trial = A_act[rank_rows + [i]]
        if np.linalg.matrix_rank(trial, tol=1e-10) == len(rank_rows) + 1:
            rank_rows.append(i)
    A_act, b_act, upper = A_act[rank_rows], b_act[rank_rows], upper[rank_rows]
    n, m = qp.P.shape[0], len(A_act)
    K = np.block([[qp.P, A_act.T], [A_act, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.r_[-qp.q, b_act])
    return sol[:n], sol[n:], upper


def test_qp_matches_an_independent_kkt_solve(inserted):
    ctrl = PredictiveController(load_robot("needle-holder-6dof"))
    qp, _ = ctrl.build_qp(inserted, TARGET, np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0]))
    solver = osqp.OSQP()
    solver.setup(P=sps.csc_matrix(np.triu(qp.P)), q=qp.q, A=sps.csc_matrix(qp.A),
                 l=np.maximum(qp.lower, -1e30), u=np.minimum(qp.upper, 1e30), verbose=False, eps_abs=1e-12,
                 eps_rel=1e-12, max_iter=200_000, polishing=True)
    res = solver.solve(raise_error=False)
    assert res.info.status == "solved"
    x_kkt, lam, upper = _kkt_solve(qp, res.x)
    # compared in the controller's scaled variables z = u / S (S: 2 mm/s, 0.1 rad/s), which are O(1):
    # the KKT solution on OSQP's active set is the same point to 1e-6, and satisfies every constraint
    S = ctrl._S
    np.testing.assert_allclose(res.x / S, x_kkt / S, rtol=0, atol=1e-6)
    Ax = qp.A @ x_kkt
    assert np.all(Ax >= qp.lower - 1e-8) and np.all(Ax <= qp.upper + 1e-8)
    # and it is optimal: Px + q = -Aᵀλ with λ >= 0 on active upper bounds, <= 0 on lower ones
    # (multipliers are O(1e3) here; 1e-6 of that is round-off)
    scale = max(1.0, np.abs(lam).max())
    assert np.all(lam[upper] >= -1e-6 * scale) and np.all(lam[~upper] <= 1e-6 * scale)
    # the production settings (OSQP residual tolerance 1e-5, warm start) give the first command to
    # 1e-3 relative (a first-order solver's solution error is its tolerance times the conditioning)
    step = ctrl.step(inserted, TARGET, np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0]))
    assert step.status == "solved"
    np.testing.assert_allclose(step.command / S[:6], x_kkt[:6] / S[:6], rtol=1e-3, atol=1e-3)


def test_infeasible_qp_falls_back_safely(inserted):
    # a robot too slow for the minimum insertion speed: the QP is primal infeasible
    slow = RobotParams("slow", 1000.0, (0.01, 0.01, 5e-4, 0.3, 0.3, 1.5), (0.05,) * 3 + (1.0,) * 3,
                       (1.0,) * 3 + (20.0,) * 3)
    ctrl = PredictiveController(slow, PredictiveSettings(min_insertion_speed_m_s=1e-3))
    step = ctrl.step(inserted, TARGET, np.zeros(6))
    assert step.status.startswith("fallback")
    assert "infeasible" in step.status
    np.testing.assert_allclose(step.command, ReactiveController().command(inserted, TARGET), atol=1e-15)


def _relative_errors(ctrl, model, du, eps=0.1):
    """Relative error of the linearised tip and direction response to the blocked plan change ``du``, against
    central differences of the rollout itself (the model solved along z ± ε du)."""
    z = ctrl.nominal(model)
    lin = ctrl.linearise(model, z)
    T, D = np.concatenate(lin.T), np.concatenate(lin.D)
    tp, dp, _ = rollout(model, ctrl.horizon, z + eps * du)
    tm, dm, _ = rollout(model, ctrl.horizon, z - eps * du)
    fd_t = ((tp - tm)[1:] / (2 * eps)).ravel()
    fd_d = ((dp - dm)[1:] / (2 * eps)).ravel()
    return (np.linalg.norm(T @ du - fd_t) / np.linalg.norm(fd_t),
            np.linalg.norm(D @ du - fd_d) / np.linalg.norm(fd_d))


@pytest.mark.parametrize("scales", [(2e-4, 2e-4, 2e-4, 0.02, 0.02, 0.0), (0.0, 0.0, 0.0, 0.0, 0.0, 0.1),
                                    (2e-4, 2e-4, 2e-4, 0.02, 0.02, 0.1)], ids=["translate-tilt", "roll", "all"])
def test_linearised_tip_matches_a_perturbed_rollout(inserted, scales):
    """T, D against the rollout, for translations and tilts, for a roll of the bevel, and for both.

    ε = 0.1 (0.02 mm/s, 2 mrad/s, 10 mrad/s of roll): the rollout freezes cut nodes at discrete depths, which makes
    tiny differences noisy; ε = 0.3 gives the same errors to 1e-3, so this is the linear range.  What is left is the
    propagation's own approximation (the tissue's reaction to a changed direction and to a rolled bevel is not in
    it): measured over draws 0-3, tip and direction, 2.4-6.5 % and 0.6-2.5 % (translate-tilt), 4.4-8.4 % and
    4.2-8.4 % (roll), 2.3-6.5 % and 0.6-2.5 % (all); this draw (0) within 10 % of the response.
    """
    ctrl = PredictiveController(load_robot("needle-holder-6dof"))
    B = len(ctrl.horizon.blocks)
    du = np.random.default_rng(0).normal(size=6 * B) * np.tile(scales, B)  # the base's shaft is world z here
    err_t, err_d = _relative_errors(ctrl, inserted, du)
    assert err_t < 0.10 and err_d < 0.10


def test_the_bevel_state_is_what_captures_a_roll(inserted):
    """Without the bevel's roll as a state, a roll acts through the instantaneous Jacobians only: measured 79-101 %
    off over the horizon in draws 0-3 (the bevel's effect accumulates with insertion); with it 4-8 % (previous
    test).  Asserted: more than 50 % off."""
    ctrl = PredictiveController(load_robot("needle-holder-6dof"), PredictiveSettings(bevel_state=False))
    B = len(ctrl.horizon.blocks)
    du = np.random.default_rng(0).normal(size=6 * B) * np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 0.1], B)
    err_t, err_d = _relative_errors(ctrl, inserted, du)
    assert err_t > 0.5 and err_d > 0.5


@pytest.mark.parametrize("with_obstacle", [False, True], ids=["plain", "obstacle"])
def test_constraint_matrix_fits_the_fixed_sparsity_pattern(inserted, with_obstacle):
    """Every entry the QP fills lies in the pattern OSQP is updated through (one outside would be dropped); with
    an obstacle 4 mm ahead of the tip its tip, axis and slack rows are filled as well."""
    st = inserted.state
    centre = st.tip + 4e-3 * st.tip_direction / np.linalg.norm(st.tip_direction) + np.array([6e-4, 0.0, 0.0])
    obstacle = Obstacle(tuple(centre), 5e-4) if with_obstacle else None
    ctrl = PredictiveController(load_robot("needle-holder-6dof"), obstacle=obstacle)
    qp, _ = ctrl.build_qp(inserted, TARGET, np.zeros(6))
    if with_obstacle:
        rows, slack = ctrl.qp.rows("obstacle"), ctrl.qp.columns("obstacle")
        assert np.count_nonzero(qp.A[rows, :ctrl._n]) > 0 and np.all(qp.A[rows, slack] == 1.0)
    assert ctrl.qp.fits_pattern(qp.A)  # nothing would be dropped by the in-place update


def test_the_plan_takes_its_obstacle_stretch_bound_only_with_an_obstacle(inserted):
    """``obstacle_stretch_bound_m`` (5 mm by default) replaces ``stretch_bound_m`` in the stretch rows only
    while the controller has an obstacle (None: never).  Each row is the octagon's, lo = −w − now and
    hi = w − now with w = max((bound − margin)·cos 22.5°, |now|), so its width hi − lo is 2·max((bound −
    margin)·cos 22.5°, |now|): checked on every row for both bounds (to round-off, 1e-15 relative: a subtraction
    of numbers of a few mm).  Without an obstacle the setting changes nothing (bitwise)."""
    import math

    from mpc_needle.errors import ParameterError

    st = inserted.state
    far = Obstacle(tuple(st.tip + np.array([0.0, 0.03, 0.0])), 5e-4)  # 3 cm aside: no obstacle row binds
    robot = load_robot("needle-holder-6dof")
    d = PredictiveSettings()
    assert d.obstacle_stretch_bound_m == 5e-3 and d.stretch_bound_m == 3e-3

    def rows(settings, obstacle):
        ctrl = PredictiveController(robot, settings, obstacle=obstacle)
        qp, _ = ctrl.build_qp(inserted, TARGET, np.zeros(6))
        r = ctrl.qp.rows("stretch")
        return qp.upper[r] - qp.lower[r], -(qp.upper[r] + qp.lower[r]) / 2, ctrl

    plain, _, c0 = rows(replace(d, obstacle_stretch_bound_m=None), None)
    same, _, c1 = rows(d, None)
    assert c0.planning_bound_m == c1.planning_bound_m == d.stretch_bound_m
    assert np.array_equal(plain, same)
    for settings, bound in ((replace(d, obstacle_stretch_bound_m=None), d.stretch_bound_m),
                            (d, d.obstacle_stretch_bound_m)):
        width, now, ctrl = rows(settings, far)
        assert ctrl.planning_bound_m == bound
        expect = 2 * np.maximum((bound - d.stretch_margin_m) * math.cos(math.pi / 8), np.abs(now))
        np.testing.assert_allclose(width, expect, rtol=1e-15, atol=0.0)
    # some rows are inside the 3 mm octagon, so the bound decides their width
    assert np.any(np.abs(now) < (d.stretch_bound_m - d.stretch_margin_m) * math.cos(math.pi / 8))
    for bad in (0.0, d.stretch_margin_m, float("nan")):
        with pytest.raises(ParameterError, match="obstacle_stretch_bound_m"):
            PredictiveSettings(obstacle_stretch_bound_m=bad)
    with pytest.raises(ParameterError, match="stretch_bound_m"):
        PredictiveSettings(stretch_bound_m=5e-5)


@pytest.mark.parametrize("roll_every, bevel_state, rolls, jacobians", [
    (10, True, [0, 10, 20, 30], [0, 11, 21, 31]),  # the Jacobian's recomputation waits one step
    (1, True, list(range(32)), [0, 11, 22]),        # the bevel's every step: never more than one
    (10, False, [], [0, 10, 20, 30]),               # no bevel state: every 10 steps, as before
])
def test_the_stretch_jacobian_and_the_bevel_effect_are_not_recomputed_in_the_same_step(
        inserted, monkeypatch, roll_every, bevel_state, rolls, jacobians):
    # both are recomputed every 10 steps by default; a step that did both set the step time's 95th percentile,
    # so the stretch Jacobian's recomputation waits one step when it falls on the bevel's (the first step
    # computes both), and never longer
    import mpc_needle.control.predictive as predictive

    done: list[str] = []
    for name in ("stretch_jacobian", "roll_sensitivity"):
        real = getattr(predictive, name)
        monkeypatch.setattr(predictive, name, lambda *a, _f=real, _n=name, **k: done.append(_n) or _f(*a, **k))
    settings = PredictiveSettings(roll_sensitivity_every=roll_every, bevel_state=bevel_state)
    ctrl = PredictiveController(load_robot("needle-holder-6dof"), settings)
    per_step = []
    for _ in range(32):
        done.clear()
        ctrl.step(inserted, TARGET, np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0]))
        per_step.append(set(done))
    assert [k for k, d in enumerate(per_step) if "roll_sensitivity" in d] == rolls
    assert [k for k, d in enumerate(per_step) if "stretch_jacobian" in d] == jacobians
