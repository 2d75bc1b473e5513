"""Plain helpers and constants shared by tests in several subdirectories (fixtures are in ``conftest.py``)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from hypothesis import HealthCheck, settings

from mpc_needle.model.codegen.build import ModelFunctions, vm_functions
from mpc_needle.model.codegen.layout import ShapeLayout
from mpc_needle.model.robot_params import load_robot

#: Frame rate of the simulated camera, Hz.
FPS = 30.0

#: The default robot and its limits (control, sim and experiments tests).
ROBOT = load_robot("needle-holder-6dof")
VMAX, AMAX, JMAX = (np.array(x) for x in (ROBOT.max_velocity, ROBOT.max_acceleration, ROBOT.max_jerk))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(np.asarray(axis, float) * angle).as_matrix()


def examples_settings(examples: int) -> settings:
    """Reproducible hypothesis settings: derandomised, no database, no deadline (solves vary with machine load)."""
    return settings(max_examples=examples, deadline=None, derandomize=True, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@lru_cache(maxsize=None)
def vm_for(layout: ShapeLayout) -> ModelFunctions:
    """VM functions of a layout, built once per test session (a fraction of a second each, no compiler)."""
    return vm_functions(layout)
