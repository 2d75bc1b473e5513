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
from mpc_needle.control.predictive import PredictiveController, PredictiveSettings
from mpc_needle.control.reactive import ReactiveController
from mpc_needle.model.robot_params import RobotParams, load_robot
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_settings import TargetingSettings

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


SHORT = replace(TargetingSettings(motion="still", seed=0), target_depth_m=0.03, target_lateral_m=0.002)


@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_still_tissue_target_reached_within_half_a_millimetre(controller, tracking_functions):
    # the paper's scenario: 8 cm deep, 4 mm off the initial axis, seed 0
    r = run_targeting(TargetingSettings(controller=controller, motion="still", seed=0), functions=tracking_functions)
    assert r.end_reason == "target depth reached"
    assert r.targeting_error_m < 0.5e-3
    assert r.motion["limits_respected"]
    s = r.summary()
    assert s["qp_status_counts"].get("stopped") == 1
    assert abs(s["final_depth_error_mm"]) < 0.5
    if controller == "predictive":
        assert s["qp_status_counts"].get("solved", 0) > 0.95 * (len(r.qp_status) - 1)
    else:  # the reactive law stays within the tissue-stretch bound here: the guard never changes a command
        assert s["stretch_limited_steps"] == 0 and s["max_model_stretch_mm"] < s["stretch_bound_mm"]
    json.dumps(s, allow_nan=False)


def test_infeasible_run_falls_back_every_step_and_ends_with_a_reason(tmp_path, tracking_functions):
    robot = tmp_path / "slow.toml"
    robot.write_text('[robot]\nname = "slow"\nservo_rate_hz = 1000.0\n'
                     'max_velocity = [0.01, 0.01, 0.0005, 0.3, 0.3, 1.5]\n'
                     'max_acceleration = [0.05, 0.05, 0.05, 1.0, 1.0, 5.0]\nmax_jerk = [1, 1, 1, 20, 20, 100]\n')
    r = run_targeting(replace(SHORT, controller="predictive", robot=str(robot), target_depth_m=0.01),
                      functions=tracking_functions)
    s = r.summary()
    # insertion at 0.5 mm/s cannot reach 1 cm within twice the nominal 5 s: the time limit ends it
    assert s["end_reason"] == "time limit" and not s["reached"]
    fallbacks = sum(v for k, v in s["qp_status_counts"].items() if k.startswith("fallback"))
    # nearly every step (a tilted shaft lets lateral speed add to the insertion speed, so a few
    # QPs become feasible), each recorded with its reason
    assert fallbacks > 0.9 * (len(r.qp_status) - 1)
    infeasible = sum(v for k, v in s["qp_status_counts"].items() if "infeasible" in k)  # incl. "... inaccurate"
    assert infeasible > 0.8 * (len(r.qp_status) - 1)
    assert sum(s["qp_status_counts"].values()) == len(r.qp_status)
    assert s["limits_respected"] and s["clipped_commands"] > 0


def test_comparison_does_not_depend_on_the_number_of_workers():
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    base = ComparisonSettings(seeds=2, motions=("manual",), controllers=("reactive",), ukf=(True,),
                              rates_hz=(30.0,), workers=1, base=replace(SHORT, motion="manual", target_depth_m=0.02))
    one = run_comparison(base)
    two = run_comparison(replace(base, workers=2))
    keys = ("targeting_error_mm", "max_tissue_stretch_mm", "model_tip_error_mm", "final_depth_error_mm")
    assert [[t[k] for k in keys] for t in one.trials] == [[t[k] for k in keys] for t in two.trials]


def test_target_cli_json(capsys):
    assert main(["target", "--controller", "reactive", "--motion", "still", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"targeting_error_mm", "reached", "max_tissue_stretch_mm", "controller_ms",
                        "qp_status_counts", "limits_respected", "max_model_stretch_mm", "stretch_bound_mm",
                        "stretch_limited_steps", "braked_ticks"}
    assert out["reached"] and out["limits_respected"]


def test_target_cli_rejects_a_rate_that_does_not_divide_30(capsys):
    assert main(["target", "--rate", "7"]) == 2
    assert "rate" in capsys.readouterr().err


def test_compare_writes_markdown_and_json(tmp_path, tracking_functions):
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    cs = ComparisonSettings(seeds=1, motions=("still",), controllers=("reactive",), ukf=(True, False),
                            rates_hz=(30.0,), workers=1, base=SHORT)
    res = run_comparison(cs)
    assert len(res.configurations) == 2
    paths = res.save(tmp_path)
    text = paths[0].read_text()
    assert "| still | reactive | on | 30 Hz |" in text and "| still | reactive | off | 30 Hz |" in text
    data = json.loads(paths[1].read_text())
    assert data["configurations"][0]["limits_respected"] is True
    assert paths[2].name == "fig5_still.png" and paths[2].stat().st_size > 10_000
    from mpc_needle.plotting.comparison import plot_fig5
    ax = plot_fig5(res, "still").axes[0]
    assert ax.get_xlabel() == "tip depth (mm)" and len(ax.lines) == 4  # model + measured, two configurations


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
