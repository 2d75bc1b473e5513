"""The MPC's faults, each injected: OSQP not solving (iteration limit, inaccurate, NaN data, exceptions)
falls back to the reactive command, and a failing reactive fallback stops."""

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np

from mpc_needle.control.predictive import PredictiveController, PredictiveSettings
from mpc_needle.control.reactive import ReactiveController

from ..helpers import ROBOT
from .helpers import TARGET, V0


def _assert_reactive(step, model, status):
    """The step fell back with ``status`` and sent exactly the reactive command for the same model."""
    assert step.status == status
    np.testing.assert_array_equal(step.command, ReactiveController().command(model, TARGET))


def test_iteration_limit_falls_back_to_the_reactive_command(inserted):
    ctrl = PredictiveController(ROBOT, PredictiveSettings(max_iter=5))
    step = ctrl.step(inserted, TARGET, V0)
    _assert_reactive(step, inserted, "fallback: maximum iterations reached")
    assert step.iterations == 5 and ctrl.plan is None  # the next step starts from nominal insertion


def test_solved_inaccurate_is_not_accepted(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    assert ctrl.step(inserted, TARGET, V0).status == "solved"
    real = ctrl.solver.solve

    def inaccurate(raise_error=False):
        res = real(raise_error=raise_error)
        return SimpleNamespace(x=res.x, info=SimpleNamespace(status="solved inaccurate", iter=res.info.iter,
                                                             solve_time=res.info.solve_time))

    monkeypatch.setattr(ctrl.solver, "solve", inaccurate)
    _assert_reactive(ctrl.step(inserted, TARGET, V0), inserted, "fallback: solved inaccurate")


def test_nan_in_the_linearisation_falls_back(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    real = ctrl.linearise

    def poisoned(*args, **kw):
        lin = real(*args, **kw)
        T = lin.T.copy()
        T[4, 1, 7] = math.nan  # one sensitivity of the tip to the plan
        return replace(lin, T=T)

    monkeypatch.setattr(ctrl, "linearise", poisoned)
    _assert_reactive(ctrl.step(inserted, TARGET, V0), inserted, "fallback: non-finite QP data")


def test_osqp_exception_falls_back_and_sets_up_afresh(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    ctrl.step(inserted, TARGET, V0)

    def broken(**kw):
        raise ValueError("injected")

    monkeypatch.setattr(ctrl.solver, "update", broken)
    _assert_reactive(ctrl.step(inserted, TARGET, V0), inserted, "fallback: OSQP error (injected)")
    assert ctrl.solver is None
    assert ctrl.step(inserted, TARGET, V0).status == "solved"  # a new solver


def test_nonfinite_jacobian_stops_when_the_reactive_fallback_fails_too(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    # a Jacobian with a NaN that slips past the model's own check: the QP data is non-finite, and the
    # reactive law's least squares fails on it too
    monkeypatch.setattr(inserted, "tip_jacobian", lambda: np.full((6, 6), math.nan))
    real_rollout = inserted.rollout_poses

    def nan_rollout(*args, **kw):  # the rollout's Jacobians (one kernel call with the compiled model) too
        tips, dirs, jacs = real_rollout(*args, **kw)
        return tips, dirs, np.full_like(jacs, math.nan)

    monkeypatch.setattr(inserted, "rollout_poses", nan_rollout)
    step = ctrl.step(inserted, TARGET, V0)
    assert step.status == "fallback: non-finite QP data; reactive failed: stop"
    np.testing.assert_array_equal(step.command, np.zeros(6))
    rstep = ReactiveController().step(inserted, TARGET)
    assert rstep.status == "reactive failed: stop" and not rstep.command.any()

    def raising():
        raise FloatingPointError("tip Jacobian has non-finite values")  # the model's own check

    monkeypatch.setattr(inserted, "tip_jacobian", raising)
    monkeypatch.setattr(inserted, "rollout_poses", lambda *args, **kw: raising())  # its Jacobians are checked too
    step = ctrl.step(inserted, TARGET, V0)
    assert step.status == ("fallback: linearisation failed (tip Jacobian has non-finite values); "
                           "reactive failed: stop")
    np.testing.assert_array_equal(step.command, np.zeros(6))


def test_primal_infeasible_is_solved_again_without_the_trust_region(inserted, monkeypatch):
    """An infeasible first solve (here injected) is repeated once with the trust region's rows opened to the rate
    bounds: the step is then "solved without trust region", with both solves' iterations, and the kept QP has the
    opened bounds."""
    ctrl = PredictiveController(ROBOT)
    assert ctrl.step(inserted, TARGET, V0).status == "solved"
    real = ctrl.solver.solve
    calls = []

    def first_infeasible(raise_error=False):
        res = real(raise_error=raise_error)
        calls.append(res.info.iter)
        if len(calls) == 1:
            return SimpleNamespace(x=None, info=SimpleNamespace(status="primal infeasible", iter=res.info.iter,
                                                                solve_time=res.info.solve_time))
        return res

    monkeypatch.setattr(ctrl.solver, "solve", first_infeasible)
    step = ctrl.step(inserted, TARGET, V0)
    assert step.status == "solved without trust region" and step.iterations == sum(calls) and len(calls) == 2
    rows, bound = ctrl.qp.rows("trust"), ctrl.qp.term("trust").rate_bound
    np.testing.assert_array_equal(ctrl.last_qp.lower[rows], -bound)
    np.testing.assert_array_equal(ctrl.last_qp.upper[rows], bound)
