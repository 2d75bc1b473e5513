"""The MPC's blocked horizon: block bookkeeping, the rollout's sub-steps against the model stepped by hand, and the
terminal crossing's Jacobian against finite differences of the rollout."""

import numpy as np
import pytest

from mpc_needle.control.horizon import BlockedHorizon, rollout
from mpc_needle.control.predictive import PredictiveController
from mpc_needle.errors import ParameterError
from mpc_needle.model.geometry import exp_so3
from mpc_needle.model.tissue_stretch import lateral_basis

from ..helpers import ROBOT
from .helpers import TARGET


def test_blocks_expand_and_count_their_steps():
    h = BlockedHorizon(0.4, (1, 2, 3))
    assert h.steps == 6 and h.variables == 18 and h.duration_s == pytest.approx(2.4)
    z = np.arange(18.0)
    plan = h.expand(z)
    np.testing.assert_array_equal(plan[:, 0], [0, 6, 6, 12, 12, 12])
    np.testing.assert_array_equal(h.block_ends, [1, 3, 6])
    # L[c, b]: steps of block b before the end of block c
    np.testing.assert_array_equal(h.steps_before(), [[1, 0, 0], [1, 2, 0], [1, 2, 3]])


@pytest.mark.parametrize("blocks", [(), (1, 0), (1.5,)])
def test_bad_blocks_are_refused(blocks):
    with pytest.raises(ParameterError, match="blocks"):
        BlockedHorizon(0.4, blocks)


def test_rollout_sub_steps_match_the_model_stepped_by_hand(inserted):
    """A fast insertion (3 mm/s x 0.4 s = 1.2 mm per step, beyond the 1 mm cut segment) with a rotation is split
    into sub-steps; the tips at the step ends equal those of the model updated through the same sub-poses (the
    kernel and the Python reference agree to round-off: 1e-12 m)."""
    h = BlockedHorizon(0.4, (1, 2))
    d_b = inserted.rotation[:, 2]
    z = np.r_[3e-3 * d_b, 0.0, 0.01, 0.0, 2e-3 * d_b, 0.01, 0.0, 0.02]
    tips, dirs, _ = rollout(inserted, h, z)
    model = inserted
    snap = model.snapshot()
    p, R = model.position, model.rotation
    expected = [model.state.tip]
    for u in h.expand(z):
        sub = max(1, int(np.ceil(abs(u[:3] @ d_b) * h.step_s / (0.9 * model.discretisation.cut_segment_length_m))))
        for _ in range(sub):
            p = p + u[:3] * h.step_s / sub
            R = exp_so3(u[3:] * h.step_s / sub) @ R
            model.update(p, R)
        expected.append(model.state.tip)
    model.restore(snap)
    np.testing.assert_allclose(tips, np.array(expected), rtol=0, atol=1e-12)


def test_crossing_jacobian_matches_finite_differences(inserted):
    """The lateral error where the tip axis crosses the target depth (the free-arrival terminal term), against
    central differences of the rollout along z ± ε dz.  ε = 0.1 as for the tip (the rollout's discrete cut
    nodes; ε = 0.3 gives the same to 1e-3); measured 1.4-6.9 % over draws 0-4 (3.3 % for this one), asserted
    within 10 % (the propagation's own approximation, as for the tip)."""
    ctrl = PredictiveController(ROBOT)
    h = ctrl.horizon
    z = ctrl.nominal(inserted)
    normal = inserted.surface_normal
    Bl = lateral_basis(normal)
    goals = np.broadcast_to(TARGET, (h.steps + 1, 3))
    lin = ctrl.linearise(inserted, z)
    k = h.steps  # the target (8 cm) is beyond the horizon from 4.2 cm: the crossing from the last step
    _, M = ctrl._crossing(k, lin, goals, normal, Bl, None, h.step_s)

    def hit(zz):
        tips, dirs, _ = rollout(inserted, h, zz)
        t, d = tips[k], dirs[k]
        lam = float(normal @ (TARGET - t)) / float(normal @ d)
        return Bl @ (TARGET - (t + lam * d))

    du = np.random.default_rng(1).normal(size=h.variables) * np.tile([2e-4, 2e-4, 2e-4, 0.02, 0.02, 0.1],
                                                                     len(h.blocks))
    eps = 0.1
    fd = (hit(z + eps * du) - hit(z - eps * du)) / (2 * eps)
    assert np.linalg.norm(M @ du - fd) < 0.10 * np.linalg.norm(fd)
