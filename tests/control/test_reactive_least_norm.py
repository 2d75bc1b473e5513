"""The reactive law's closed-form least-norm solve against the SVD pseudo-inverse it replaced (``lstsq``).

For a full-row-rank A both give x = Aᵀ (A Aᵀ)⁻¹ b.  They round differently: the closed form squares A's
condition number, so its relative error is a few ulps times cond(A)²; the tasks below have cond(A) ≤ 1e3
(the real ones about 1e1-1e2), hence the tolerance 1e-9 relative to |x|, a margin of 10 over 1e6 × 1e-16.
"""

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.control.reactive import MAX_FACTOR_RATIO, ReactiveController, least_norm


def _lstsq(A, b):
    return np.linalg.lstsq(A, b, rcond=1e-10)[0]


def test_random_wide_systems_match_the_pseudo_inverse():
    rng = np.random.default_rng(12)
    for _ in range(200):
        A = rng.normal(size=(4, 6)) * 10.0 ** rng.uniform(-3, 3)
        A[:, rng.integers(6)] *= 10.0 ** rng.uniform(-1.5, 1.5)  # uneven columns, cond up to about 1e3
        b = rng.normal(size=4)
        ref = _lstsq(A, b)
        np.testing.assert_allclose(least_norm(A, b), ref, rtol=0, atol=1e-9 * np.linalg.norm(ref))


def test_dependent_rows_go_to_the_pseudo_inverse():
    """Two equal rows (rank 3): A Aᵀ has no usable factor, and the answer is lstsq's own, bit for bit."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 6))
    A[3] = A[1]
    b = np.array([1.0, 2.0, -1.0, 2.0])
    np.testing.assert_array_equal(least_norm(A, b), _lstsq(A, b))
    A[3] = A[1] * (1 + 1e-13)  # nearly dependent: no factor, or one whose diagonal spans more than the ratio
    try:
        diag = np.diagonal(np.linalg.cholesky(A @ A.T))
        assert diag.min() * MAX_FACTOR_RATIO < diag.max()
    except np.linalg.LinAlgError:
        pass
    np.testing.assert_array_equal(least_norm(A, b), _lstsq(A, b))


@pytest.mark.parametrize("depth_m", [0.0, 0.02, 0.08])
def test_the_reactive_command_matches_the_pseudo_inverse_on_the_model(make_chiba, depth_m):
    """The command on the model's own task (tip velocity rows and roll row, weighted), outside the tissue,
    just in and deep, against the weighted lstsq solve of the same task."""
    model = make_chiba()
    if depth_m:
        run_steps(model, f"insert:{depth_m}")
    ctrl = ReactiveController()
    target = model.state.tip + np.array([3e-3, -2e-3, 2e-2])
    V = ctrl.command(model, target)
    J = model.tip_jacobian()
    st = model.state
    d = st.tip_direction / np.linalg.norm(st.tip_direction)
    w = np.diag([1, 1, 1] + [1 / ctrl.settings.rotation_scale_m] * 3)
    to_target = target - st.tip
    rhs = np.r_[ctrl.settings.tip_speed_m_s * to_target / np.linalg.norm(to_target), ctrl.roll_rate(model, target)]
    ref = w @ _lstsq(np.vstack([J[:3], d @ J[3:]]) @ w, rhs)
    np.testing.assert_allclose(V, ref, rtol=0, atol=1e-9 * np.linalg.norm(ref))
