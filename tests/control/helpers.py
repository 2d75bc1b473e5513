"""Shared by the controller tests: the target, the nominal insertion command, and a check of the QP's pattern."""

import numpy as np

TARGET = np.array([0.004, 0.0, 0.08])
V0 = np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0])


def fits_pattern(ctrl, A: np.ndarray) -> bool:
    """Whether the dense constraint matrix A of ``ctrl``'s QP has no entry outside its fixed sparsity pattern
    (OSQP is updated through the pattern's values only: an entry outside would be dropped)."""
    return not np.any(A[ctrl._A_pattern.toarray() == 0])
