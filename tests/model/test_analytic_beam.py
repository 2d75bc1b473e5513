"""Against the exact solution of a beam partly embedded in a Winkler foundation."""

import numpy as np

from mpc_needle import Discretisation, NeedleModel, TissueParams, run_steps

from .analytic import winkler_partly_embedded

KT = 3203.0
SHIFT = 1e-3


def _shifted(needle, disc, backend, functions=None):
    """Symmetric tip, straight insertion (straight cut path on the axis), then a lateral base shift."""
    m = NeedleModel(needle, TissueParams.uniform(KT), disc, backend=backend, functions=functions)
    run_steps(m, "insert:0.08")
    m.update(m.position + [SHIFT, 0.0, 0.0], m.rotation)
    s = np.linspace(0.0, needle.length_m, 500)
    exact = winkler_partly_embedded(s, SHIFT, m.state.free_length_m, m.state.inserted_length_m,
                                    needle.bending_stiffness_nm2, KT)
    err = np.abs(m.points(s)[:, 0] - exact).max() / np.abs(exact).max()
    return m, err


def test_default_discretisation_within_1e_3(chiba, chiba_functions):
    needle = chiba.with_tip("symmetric")
    m, err = _shifted(needle, Discretisation(), "compiled", chiba_functions)
    # the acceptance bound: max deflection error <= 1e-3 of the max deflection
    assert err < 1e-3
    # the other coordinates stay exactly on the straight cut path (decoupled, zero load)
    s = np.linspace(0.0, needle.length_m, 50)
    assert np.abs(m.points(s)[:, 1]).max() < 1e-15


def test_converges_as_segments_shrink(chiba):
    needle = chiba.with_tip("symmetric")
    errs = [_shifted(needle, Discretisation(segment_length_m=h), "vm")[1] for h in (0.01, 0.005, 0.0025)]
    # cubic Rayleigh-Ritz: O(h⁴) is 16x per halving (measured 21x and 12x); an order loss
    # (O(h³): 8x, O(h²): 4x) fails the > 8x bound
    assert errs[0] > 8 * errs[1] > 64 * errs[2]
