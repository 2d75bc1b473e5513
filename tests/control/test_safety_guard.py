"""The tissue-stretch guard passes a safe command and corrects one that would push the stretch past its bound."""

import numpy as np
import pytest

from mpc_needle.control.safety_guard import STRETCH_SLACK_M, StretchGuard
from mpc_needle.sim.robot import Robot

from ..helpers import ROBOT
from .helpers import V0


def test_guard_passes_a_safe_command_and_corrects_a_pushing_one(inserted):
    robot = Robot(ROBOT, inserted.position, inserted.rotation)
    robot.set_command(V0)
    robot.step(0.5)  # inserting steadily (the guard uses its velocity; the pose is the model's)
    guard = StretchGuard(3e-3, 1 / 30)
    now = guard.stretch(inserted)
    assert 0 < now < 3e-3
    # nominal insertion: within the bound, untouched
    ok = guard.step(inserted, V0, robot)
    assert not ok.limited and np.array_equal(ok.command, V0)
    # a lateral push that, with the stop after it, would add 4.2 µm of stretch (measured), with 2 µm of room
    push = np.array([0.01, 0.0, 2e-3, 0.0, 0.0, 0.0])
    assert guard.step(inserted, push, robot).predicted_m > now + 4e-6
    tight = StretchGuard(now + 2e-6, 1 / 30)
    out = tight.step(inserted, push, robot)
    assert out.limited and out.reason == "" and not np.array_equal(out.command, push)
    assert now < out.predicted_m <= now + 2e-6 + STRETCH_SLACK_M  # as far as allowed, no further
    assert out.command[2] == pytest.approx(push[2], rel=1e-3)  # still inserting: a small lateral correction
