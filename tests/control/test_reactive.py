"""The reactive law: its command moves the tip toward the target at the nominal speed, and its roll rate."""

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.control.reactive import ReactiveController

from ..helpers import rotation_about
from .helpers import TARGET

#: Time step of the central differences below, s (the base moves about 2 µm either way).
DT = 1e-3


def _moved(model, V, t):
    """The model's shape after the base follows the screw V = (v, ω) (world frame, ω about the base point) for
    t seconds, solved by the model itself (``peek``: the current cut path, nothing changes)."""
    w = V[3:]
    R = rotation_about(w / np.linalg.norm(w), np.linalg.norm(w) * t) @ model.rotation
    return model.peek(model.position + V[:3] * t, R)


def _bevel_angle(state, axis, e1):
    """Angle (rad) of the bevel side (cutting point minus tip) about ``axis``, from ``e1`` (both unit, ⟂)."""
    b = state.cut_point - state.tip
    return float(np.arctan2(np.cross(e1, b) @ axis, e1 @ b))


@pytest.mark.parametrize("steps", ["insert:0.04,shift-x:0.0005,insert:0.002",     # tip on a frozen cut node
                                   "insert:0.04,shift-x:0.0005,insert:0.0023"])   # tip cutting, open piece
def test_reactive_command_moves_the_model_tip_toward_the_target_at_2_mm_per_s(steps, make_chiba):
    model = make_chiba()
    run_steps(model, steps)
    st = model.state
    tip, d = st.tip.copy(), st.tip_direction / np.linalg.norm(st.tip_direction)
    V = ReactiveController().command(model, TARGET)
    plus, minus = _moved(model, V, DT), _moved(model, V, -DT)
    assert np.array_equal(model.state.tip, tip)  # peek leaves the model alone
    # the tip velocity through the model's own solve, by central differences (not the controller's Jacobian)
    v_tip = (plus.tip - minus.tip) / (2 * DT)
    to_target = TARGET - tip
    expected = 2e-3 * to_target / np.linalg.norm(to_target)  # at the target, 2 mm/s (paper, Section III-C)
    # Tolerance 2e-6 m/s (1e-3 of the speed).  Central differences of the exact solve: O(DT²) truncation and
    # round-off (1e-13 m / 2 ms = 5e-11 m/s) are far below it; the largest term is that peek re-samples the
    # piecewise-linear cut path at quadrature stations that slide by ~2 µm, across its kinks, while the
    # Jacobian uses one-sided tangents: measured at most 3e-7 m/s for DT from 1e-5 to 0.1 s.  A speed error
    # above 0.1 % or a direction error above 1 mrad fails it.
    assert np.linalg.norm(v_tip - expected) < 2e-6
    # the roll: the bevel starts toward +y; the tip has bent 3.4 mm that way, so the target (4 mm toward +x) lies
    # more than 90° from the bevel about the tip axis, clockwise about +z (b0 · g < 0, (b0 × g) · d < 0), and
    # more than the 2 mm deadband off the axis.  Beyond the 1 rad saturation of the 1/s gain, the commanded rate
    # turning the bevel toward it is -1 rad/s
    b0 = st.cut_point - tip
    assert b0 @ [0.0, 1.0, 0.0] > 0.999 * np.linalg.norm(b0)
    g = to_target - (to_target @ d) * d
    assert np.linalg.norm(g) > 2e-3 and b0 @ g < 0 and np.cross(b0, g) @ d < 0
    e1 = b0 - (b0 @ d) * d
    e1 /= np.linalg.norm(e1)
    roll = (_bevel_angle(plus, d, e1) - _bevel_angle(minus, d, e1)) / (2 * DT)
    # measured about the tip axis, which is θ = 1.7° off the base shaft: the lateral part of ω (0.04 rad/s) and
    # the tilt change the observed rate by at most |ω| (1 - cos θ) + |ω_lateral| sin θ ≈ 2e-3 rad/s (measured
    # 3e-4); allowed 3e-3 rad/s
    assert roll == pytest.approx(-1.0, abs=3e-3)
