"""The reactive law: its command moves the tip toward the target at the nominal speed, and its roll rate."""

import numpy as np
import pytest

from mpc_needle.control.reactive import ReactiveController

from .helpers import TARGET


def test_reactive_command_moves_the_tip_toward_the_target(inserted):
    ctrl = ReactiveController()
    V = ctrl.command(inserted, TARGET)
    J = inserted.tip_jacobian()
    to = TARGET - inserted.state.tip
    # four task rows, six unknowns: the weighted least squares solves the task exactly
    np.testing.assert_allclose(J[:3] @ V, 2e-3 * to / np.linalg.norm(to), rtol=0, atol=1e-12)
    d = inserted.state.tip_direction / np.linalg.norm(inserted.state.tip_direction)
    assert d @ J[3:] @ V == pytest.approx(ctrl.roll_rate(inserted, TARGET), abs=1e-12)
