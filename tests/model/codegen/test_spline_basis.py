"""The B-spline basis spans C2 piecewise polynomials and is clamped at the ends."""

import numpy as np
import pytest

from mpc_needle.model.codegen.spline_basis import spline_basis


@pytest.mark.parametrize("n, r", [(1, 3), (4, 3), (13, 3), (5, 4), (6, 5)])
def test_continuity_and_clamping(n, r):
    b = spline_basis(n, r)
    assert b.size == r + 1 + (n - 1) * (r - 2)
    rng = np.random.default_rng(0)
    C = rng.normal(size=(b.size, 3))
    L = float(n)  # h = 1, so s-derivatives equal u-derivatives
    for i in range(1, n):
        s = np.array([i - 1e-13, i + 1e-13])
        for d in range(3):  # C0, C1, C2: jumps vanish to round-off (values are O(1))
            v = b.evaluate(C, s, L, d)
            assert np.abs(v[0] - v[1]).max() < 1e-9
        jump3 = b.evaluate(C, s, L, 3)
        assert np.abs(jump3[0] - jump3[1]).max() > 1e-6  # generic splines are not C3
    assert np.allclose(b.evaluate(C, np.array([0.0]), L), C[0], atol=1e-14)
    assert np.allclose(b.evaluate(C, np.array([L]), L), C[-1], atol=1e-13)
    # partition of unity: constant control points give a constant curve
    ones = np.ones((b.size, 3))
    assert np.allclose(b.evaluate(ones, np.linspace(0, L, 50), L), 1.0, atol=1e-13)


@pytest.mark.parametrize("n, r", [(4, 3), (26, 5), (7, 4)])
def test_evaluation_matches_scipys_bspline(n, r):
    """Values and s-derivatives 1-3 against scipy's BSpline (de Boor's recursion, another algorithm) on the same
    clamped knots: 1e-12 relative to the largest value of each derivative (control points O(1), both sides
    accurate to a few ulps times the polynomial order), also at the breaks and both ends."""
    from scipy.interpolate import BSpline

    from mpc_needle.model.codegen.spline_basis import knot_vector

    b = spline_basis(n, r)
    rng = np.random.default_rng(1)
    C = rng.normal(size=(b.size, 3))
    L = 0.13
    h = L / n
    s = np.r_[rng.uniform(0.0, L, 40), np.arange(n + 1) * h]
    ref = BSpline(knot_vector(n, r) * h, C, r)
    for d in range(4):
        want = ref(s, nu=d)
        np.testing.assert_allclose(b.evaluate(C, s, L, d), want, rtol=0, atol=1e-12 * np.abs(want).max())
