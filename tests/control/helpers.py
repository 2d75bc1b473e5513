"""Shared by the controller tests: the target and the nominal insertion command."""

import numpy as np

TARGET = np.array([0.004, 0.0, 0.08])
V0 = np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0])

