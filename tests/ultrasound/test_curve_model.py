"""The RANSAC curve model against numpy's least squares and finite differences."""

import numpy as np
import pytest

from mpc_needle.ultrasound.curve_model import PolynomialCurve


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_fit_matches_polyfit_and_slope_matches_finite_differences(degree):
    rng = np.random.default_rng(degree)
    u = np.sort(rng.uniform(-40, 40, 50))
    v = 0.3 + 0.02 * u + 1e-3 * u ** 2 + rng.normal(0, 0.1, 50)
    w = -1.0 + 0.01 * u - 2e-5 * u ** 3 + rng.normal(0, 0.1, 50)
    model = PolynomialCurve.of_degree(degree).from_estimate(np.column_stack([u, v, w]))
    assert model
    for col, y in ((0, v), (1, w)):
        ref = np.polyfit(u, y, degree)[::-1]  # numpy's, highest power first
        np.testing.assert_allclose(model.coef[:, col], ref, rtol=1e-8, atol=1e-10)
    h = 1e-4
    fd = (model(u + h) - model(u - h)) / (2 * h)  # central differences: O(h²) on a cubic's second derivative
    np.testing.assert_allclose(model.slope(u), fd, rtol=0, atol=1e-7)
    r = model.residuals(np.column_stack([u, v, w]))
    np.testing.assert_allclose(r, np.hypot(v - model(u)[:, 0], w - model(u)[:, 1]), rtol=1e-12)


def test_too_few_or_degenerate_points_give_a_falsy_model():
    assert not PolynomialCurve.of_degree(3).from_estimate(np.zeros((3, 3)))
    assert not PolynomialCurve.of_degree(2).from_estimate(np.array([[1.0, 0, 0]] * 5))
    with pytest.raises(ValueError):
        PolynomialCurve.of_degree(7)
