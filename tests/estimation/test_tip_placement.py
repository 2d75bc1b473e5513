"""The tissue translation that puts the model tip on a measured one (:mod:`mpc_needle.estimation.tip_placement`).

References: the model's own evaluation.  A model whose tissue is translated by the returned offset (set, then
solved again, :meth:`NeedleModel.refresh`) must have its tip moved laterally by exactly the requested shift:
the tip is linear in a lateral translation of the tissue (linear springs; the surface plane slides along itself),
so the one least-squares solve is exact up to round-off.  Tolerance 1e-13 m, the solve's round-off on 0.1 m
coordinates as in ``tests/model/test_tissue_stretch.py`` (measured: 5e-18 m).
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.estimation.tip_placement import tissue_offset_for_tip
from mpc_needle.model.tissue_stretch import lateral_basis

TOL_M = 1e-13  # see the module docstring


@pytest.fixture
def bent(make_chiba):
    """A needle 6 cm deep after a 2 mm lateral base move at 2 cm: bent, with a cut path to follow."""
    m = make_chiba()
    run_steps(m, "insert:0.02,shift-y:0.002,insert:0.04")
    return m


@pytest.mark.parametrize("shift", [(1e-3, -5e-4, 3e-4), (-2e-3, 1.5e-3, 0.0), (0.0, 0.0, 0.0)])
def test_the_model_translated_by_the_placement_has_its_tip_moved_by_the_lateral_shift(bent, shift):
    shift = np.array(shift)
    bent.refresh()  # the reference state is a refresh too (it solves the open piece again: 6 nm from the insertion's)
    tip0 = bent.state.tip.copy()
    o = tissue_offset_for_tip(bent, shift)
    B = lateral_basis(bent.surface_normal)
    assert abs(float(bent.surface_normal @ o)) < 1e-18  # lateral only: nothing along the normal
    bent.tissue_offset = o
    bent.refresh()
    moved = bent.state.tip - tip0
    assert np.max(np.abs(B @ (moved - shift))) < TOL_M


def test_the_placement_leaves_the_model_unchanged(bent):
    before = (bent.state.tip.copy(), bent.tissue_offset.copy(), bent.state.control.copy())
    tissue_offset_for_tip(bent, np.array([1e-3, 1e-3, 0.0]))
    assert np.array_equal(bent.state.tip, before[0]) and np.array_equal(bent.tissue_offset, before[1])
    assert np.array_equal(bent.state.control, before[2])


def test_out_of_the_tissue_the_placement_is_the_models_own_offset(make_chiba):
    m = make_chiba()
    assert np.array_equal(tissue_offset_for_tip(m, np.array([1e-3, 0.0, 0.0])), m.tissue_offset)


def test_a_non_finite_shift_is_refused(bent):
    with pytest.raises(ValueError, match="tip_shift_m"):
        tissue_offset_for_tip(bent, np.array([np.nan, 0.0, 0.0]))
