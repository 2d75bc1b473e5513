"""What every controller offers the closed loop: the :class:`Controller` protocol and its step record."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..model.needle_model import NeedleModel

__all__ = ["Controller", "StepRecord"]


@dataclass(frozen=True)
class StepRecord:
    """What one controller step did.

    Attributes
    ----------
    command : ndarray, shape (6,)
        The base screw sent to the robot.
    status : str
        "reactive" or "reactive failed: stop", or the OSQP status ("solved", or "solved without trust region"
        after the MPC's re-solve)
        or "fallback: <why>" (the reactive command, or a stop if that failed
        too: "fallback: <why>; reactive failed: stop").
    iterations : int
    solve_ms, step_ms : float
        OSQP solve time and the whole step (rollout, linearisation, QP), ms.
    predicted_axis_error_m : float
        Transversal distance predicted at the end of the horizon, m (nan for the reactive law).
    stretch_limited : bool
        The controller's own tissue-stretch constraints were active in its
        plan (the predictive controller; the reactive law has none).
    """

    command: np.ndarray
    status: str
    iterations: int
    solve_ms: float
    step_ms: float
    predicted_axis_error_m: float
    stretch_limited: bool = False


@runtime_checkable
class Controller(Protocol):
    """A base-velocity controller of the closed loop.

    Both the reactive law (:class:`~mpc_needle.control.reactive.ReactiveController`)
    and the MPC (:class:`~mpc_needle.control.predictive.PredictiveController`)
    implement it; the loop calls nothing else.
    """

    def step(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray,
             offset_at: Callable[[float], np.ndarray] | None = None,
             stretch_offset_m: np.ndarray | None = None,
             correction_m: np.ndarray | None = None, obstacle_m: np.ndarray | None = None) -> StepRecord:
        """One control period.

        Parameters
        ----------
        model : NeedleModel
            The estimator's model at the robot's present pose, updated with the latest estimate.
        target_m : ndarray, shape (3,)
            Where the model tip should go, m (world): the target minus the visual tip correction, so that
            the tip velocity toward it is the one from visual feedback (paper eq. 14).
        robot_velocity : ndarray, shape (6,)
            The robot's present base screw (v, ω), m/s and rad/s.
        offset_at : callable, optional
            ``tau -> tissue translation (m) predicted tau seconds ahead``, or None when the
            motion model predicts none.
        stretch_offset_m : ndarray, shape (3,), optional
            The tissue translation (m, world) at which a controller with stretch constraints evaluates the
            stretch, or None for the model's own (see :mod:`mpc_needle.estimation.tip_placement`).
        correction_m : ndarray, shape (3,), optional
            The visual tip correction (measured minus model tip, m, world) already subtracted from
            ``target_m``; a controller that plans around an obstacle shifts it by the same amount.
        obstacle_m : ndarray, shape (3,), optional
            The obstacle's centre as last measured (m, world), or None (none, or not measured yet).

        Returns
        -------
        StepRecord
            The base screw to send and what the step did.
        """
        ...
