"""Targeting controllers: the reactive law, the MPC's QP against an independent KKT solve,
safe fallback, and closed-loop runs in still tissue."""

import json
from dataclasses import replace

import numpy as np
import osqp
import pytest
import scipy.sparse as sps

from mpc_needle import run_steps
from mpc_needle.cli import main
from mpc_needle.predictive_control import PredictiveController, PredictiveSettings
from mpc_needle.reactive_control import ReactiveController
from mpc_needle.robot import RobotParams, load_robot
from mpc_needle.targeting import TargetingSettings, run_targeting

TARGET = np.array([0.004, 0.0, 0.08])


@pytest.fixture
def inserted(make_chiba):
    model = make_chiba()
    run_steps(model, "insert:0.04,shift-x:0.0005,insert:0.002")
    return model


def test_reactive_command_moves_the_tip_toward_the_target(inserted):
    ctrl = ReactiveController()
    V = ctrl.command(inserted, TARGET)
    J = inserted.tip_jacobian()
    to = TARGET - inserted.state.tip
    # four task rows, six unknowns: the weighted least squares solves the task exactly
    np.testing.assert_allclose(J[:3] @ V, 2e-3 * to / np.linalg.norm(to), rtol=0, atol=1e-12)
    d = inserted.state.tip_direction / np.linalg.norm(inserted.state.tip_direction)
    assert d @ J[3:] @ V == pytest.approx(ctrl.roll_rate(inserted, TARGET), abs=1e-12)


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
    # the KKT solution on OSQP's active set is the same point: 1e-6 on velocities of order
    # 1e-3 m/s and 1e-1 rad/s, and it satisfies every constraint
    np.testing.assert_allclose(res.x, x_kkt, rtol=0, atol=1e-6)
    Ax = qp.A @ x_kkt
    assert np.all(Ax >= qp.lower - 1e-8) and np.all(Ax <= qp.upper + 1e-8)
    # and it is optimal: Px + q = -Aᵀλ with λ >= 0 on active upper bounds, <= 0 on lower ones
    # (multipliers are O(1e3) here; 1e-6 of that is round-off)
    scale = max(1.0, np.abs(lam).max())
    assert np.all(lam[upper] >= -1e-6 * scale) and np.all(lam[~upper] <= 1e-6 * scale)
    # the production settings (1e-6 tolerances, warm start) land on the same solution
    step = ctrl.step(inserted, TARGET, np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0]))
    assert step.status == "solved"
    np.testing.assert_allclose(step.command, x_kkt[:6], rtol=0, atol=2e-5)


def test_infeasible_qp_falls_back_safely(inserted):
    # a robot too slow for the minimum insertion speed: the QP is primal infeasible
    slow = RobotParams("slow", 1000.0, (0.01, 0.01, 5e-4, 0.3, 0.3, 1.5), (0.05,) * 3 + (1.0,) * 3,
                       (1.0,) * 3 + (20.0,) * 3)
    ctrl = PredictiveController(slow, PredictiveSettings(min_insertion_speed_m_s=1e-3))
    step = ctrl.step(inserted, TARGET, np.zeros(6))
    assert step.status.startswith("fallback")
    assert "infeasible" in step.status
    np.testing.assert_allclose(step.command, ReactiveController().command(inserted, TARGET), atol=1e-15)


SHORT = replace(TargetingSettings(motion="still", seed=0), target_depth_m=0.05, target_lateral_m=0.003)


@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_still_tissue_target_reached_within_half_a_millimetre(controller, tracking_functions):
    r = run_targeting(replace(SHORT, controller=controller), functions=tracking_functions)
    assert r.end_reason == "target depth reached"
    assert r.targeting_error_m < 0.5e-3
    assert r.motion["limits_respected"]
    s = r.summary()
    assert s["qp_status_counts"].get("stopped") == 1
    if controller == "predictive":
        assert s["qp_status_counts"].get("solved", 0) > 0.95 * (len(r.qp_status) - 1)
    json.dumps(s, allow_nan=False)


def test_target_cli_json(capsys):
    assert main(["target", "--controller", "reactive", "--motion", "still", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"targeting_error_mm", "reached", "max_tissue_stretch_mm", "controller_ms",
                        "qp_status_counts", "limits_respected"}
    assert out["reached"] and out["limits_respected"]


def test_target_cli_rejects_a_rate_that_does_not_divide_30(capsys):
    assert main(["target", "--rate", "7"]) == 2
    assert "rate" in capsys.readouterr().err


def test_compare_writes_markdown_and_json(tmp_path, tracking_functions):
    from mpc_needle.comparison import ComparisonSettings, run_comparison, save_comparison
    cs = ComparisonSettings(seeds=1, motions=("still",), controllers=("reactive",), ukf=(True, False),
                            rates_hz=(30.0,), workers=1, base=replace(SHORT, target_depth_m=0.03))
    res = run_comparison(cs)
    assert len(res["configurations"]) == 2
    paths = save_comparison(res, tmp_path)
    text = paths[0].read_text()
    assert "| still | reactive | on | 30 Hz |" in text and "| still | reactive | off | 30 Hz |" in text
    data = json.loads(paths[1].read_text())
    assert data["configurations"][0]["limits_respected"] is True
