"""The MPC: its QP against an independent KKT solve, safe fallback from an infeasible QP, the linearised
tip against a perturbed rollout, and the constraint matrix's fixed sparsity pattern."""

import numpy as np
import osqp
import scipy.sparse as sps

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


def test_linearised_tip_matches_a_perturbed_rollout(inserted):
    """T, D against central differences of the rollout itself (the model solved along plan ± ε δu)."""
    ctrl = PredictiveController(load_robot("needle-holder-6dof"))
    N = ctrl.settings.horizon_steps
    d_b = inserted.rotation[:, 2]
    plan = np.tile(np.r_[2e-3 * d_b, 0.0, 0.0, 0.0], N)
    rng = np.random.default_rng(0)
    # translations and tilts; a roll of the bevel is not captured by the linearisation (documented:
    # off by ~70 % over the horizon), the MPC steers the roll with the reactive law's rate
    du = rng.normal(size=6 * N) * np.tile([2e-4, 2e-4, 2e-4, 0.02, 0.02, 0.0], N)
    tips, dirs, T, D = ctrl.linearise(inserted, plan)
    # a large step: the rollout freezes cut nodes at discrete depths, which makes tiny
    # differences noisy; ε = 0.1 (0.02 mm/s, 2 mrad/s) stays in the linear range
    eps = 0.1
    tp, dp, _, _ = ctrl.linearise(inserted, plan + eps * du)
    tm, dm, _, _ = ctrl.linearise(inserted, plan - eps * du)
    fd_t = ((tp - tm)[1:] / (2 * eps)).ravel()
    fd_d = ((dp - dm)[1:] / (2 * eps)).ravel()
    # what is left is the propagation's own approximation (the tissue's reaction to a changed
    # direction is not in it): measured 3 % and 1 %; within 5 % of the response
    assert np.linalg.norm(T @ du - fd_t) < 0.05 * np.linalg.norm(fd_t)
    assert np.linalg.norm(D @ du - fd_d) < 0.05 * np.linalg.norm(fd_d)


def test_constraint_matrix_fits_the_fixed_sparsity_pattern(inserted):
    ctrl = PredictiveController(load_robot("needle-holder-6dof"))
    qp, _ = ctrl.build_qp(inserted, TARGET, np.zeros(6))
    mask = ctrl._A_pattern.toarray() != 0
    assert not qp.A[~mask].any()  # nothing would be dropped by the in-place update
