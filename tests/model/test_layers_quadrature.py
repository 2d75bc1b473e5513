"""Layer boundaries split in the quadrature, against the exact two-layer foundation solution."""

import pytest

from mpc_needle import NeedleModel, load_needle
from mpc_needle.model.params import Discretisation, TissueLayer, TissueParams

from .two_layer_beam import tip_deflection

#: The plant's discretisation (5 mm segments of order 5, 0.5 mm cut path).
PLANT = Discretisation(0.005, 5, 0.5e-3)


@pytest.mark.parametrize("boundary_m", [0.0325, 0.03])
def test_a_split_quadrature_gives_the_exact_two_layer_solution(boundary_m):
    """Symmetric tip inserted 8 cm straight into 2000 | 8000 N/m² (boundary inside a segment), then the base
    shifted 1 mm: the tip deflection of the exact solution (tests/model/two_layer_beam.py).

    With the split the Ritz solution is within 1e-8 of it (measured 1.2e-10 and 1.8e-10: the order-5 spline
    resolves the decaying waves, whose length 2π/β is 24 cm); without, the one Gauss rule across the jump
    leaves 1.9e-4 and 5.7e-4, at least 1e-4 (this test's bound)."""
    needle = load_needle("chiba-22g").with_tip("symmetric")
    tissue = TissueParams("two layers", (TissueLayer(2000.0, boundary_m), TissueLayer(8000.0)))
    depth, delta = 0.08, 1e-3
    exact = tip_deflection(needle.bending_stiffness_nm2, needle.length_m, needle.length_m - depth, boundary_m,
                           2000.0, 8000.0, delta)
    errors = []
    for splits in (2, 0):  # two splits, the second unused: the phantom's plant layout (compiled by compare)
        m = NeedleModel(needle, tissue, PLANT, layer_splits=splits)
        p0, R = m.initial_pose()
        for k in range(1, 81):
            m.update(p0 + depth * k / 80 * R[:, 2], R)
        m.update(p0 + depth * R[:, 2] + [0.0, delta, 0.0], R)
        errors.append(abs(m.state.tip[1] - exact) / abs(exact))
    assert errors[0] < 1e-8
    assert errors[1] > 1e-4
    assert abs(exact) > 1e-4  # a 0.12 mm counter-deflection: a real test of the tissue terms


def test_unused_splits_change_nothing():
    """One layer and two splits (both beyond the needle): the same shape as the unsplit model, to rounding
    (the split parts have zero length and zero weight)."""
    needle = load_needle("chiba-22g")
    tissue = TissueParams.uniform(3202.0)
    shapes = []
    for splits, mechanics in ((0, "auto"), (2, "auto"), (2, "python")):
        m = NeedleModel(needle, tissue, PLANT, layer_splits=splits, mechanics=mechanics)
        p0, R = m.initial_pose()
        for k in range(1, 41):
            m.update(p0 + 0.04 * k / 40 * R[:, 2] + [0.0, 5e-5 * k, 0.0], R)
        shapes.append(m.state.control)
    # the sums of the unsplit rule reordered by the extra zero terms: 1e-12 m on a 0.1 m needle
    assert abs(shapes[0] - shapes[1]).max() < 1e-12
    # a split layout's compiled kernel does the Python mechanics' operations in their order (kernel.py): the
    # same shape to 1e-15 m (rounding of the last bit, were an operation to differ)
    assert m.functions.kernel is not None
    assert abs(shapes[1] - shapes[2]).max() < 1e-15
