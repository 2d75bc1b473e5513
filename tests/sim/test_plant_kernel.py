"""The plant needle's mechanics in the compiled kernel against its Python reference, on one recorded sequence.

:class:`~mpc_needle.sim.plant_needle.PlantNeedle` runs in the kernel (``mechanics="kernel"``) what its Python
methods do (``mechanics="python"``, the reference): the affine placement of the rest frame, the creep of the rest
path, per-station stiffnesses of a layered tissue split at its boundaries, and the stiffening springs' fixed-point
solves.  Both are driven through the same base poses and tissue placements: insertion with lateral noise,
breathing with rotation, shear and axial motion, the creep stepped every 0.1 s, a jump of several cut segments (the
kernel subdivides it) and a tilt during an advance (the kernel hands it to the Python mechanics, on the shared
buffers).

Tolerances.  The kernel performs the reference's operations, but numpy's small matrix products (the placement
``x @ M.T`` and the spline's basis products) may sum in another order or use fused multiply-adds, so the two
differ by a few ulps per operation: about 1e-17 m on a 0.1 m needle.  The solve and the fixed point amplify
that by the problem's conditioning; the largest difference measured on this sequence is 1.1e-14 m on the
control points.  Positions are asserted to 1e-12 m (100 times that, and 1e-8 of the needle's 1e-4 m
deflections); the stiffening factors (about 1, differing by 2e-12) to 1e-10 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_needle.model.geometry import exp_so3
from mpc_needle.model.params import TissueLayer, TissueParams
from mpc_needle.sim.phantom import PhantomSettings
from mpc_needle.sim.plant_needle import PlantNeedle

POSITION_M = 1e-12
FACTOR_REL = 1e-10


@pytest.fixture(scope="module")
def layered(gelatin):
    k0 = gelatin.stiffnesses[0]
    return TissueParams("three layers", (TissueLayer(k0, 0.02, "a"), TissueLayer(2.5 * k0, 0.03, "b"),
                                         TissueLayer(0.7 * k0, math.inf, "c")), gelatin.youngs_modulus_pa)


#: The phantom's discretisation with two layer splits (the realistic plant's layout: the main job compiles it),
#: every plant effect on.
PLANT = dict(discretisation=PhantomSettings().discretisation, layer_splits=2, surface_point=(0.0, 0.0, 1e-3),
             cut_offset_m=2e-4, stiffening_d0_m=1.5e-3, iterations=3, relaxation_time_s=4.0, relaxed_fraction=0.6)


def _pair(chiba, tissue):
    kernel = PlantNeedle(chiba, tissue, mechanics="kernel", **PLANT)
    return kernel, PlantNeedle(chiba, tissue, mechanics="python", functions=kernel.functions, **PLANT)


def _placement(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A breathing field: 3 mm at 0.25 Hz, turning, sheared with depth and sliding along the normal."""
    n, lateral = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    amp = 3e-3 * math.sin(2 * math.pi * 0.25 * t_s)
    phase = abs(amp) / 3e-3
    a = np.array([amp, 0.3 * amp, 0.0])
    M = exp_so3(0.03 * phase * n) @ exp_so3(0.02 * phase * lateral) + 2.0 * np.outer(a, n)
    return M, a + 1e-3 * phase * n


def _assert_close(a: PlantNeedle, b: PlantNeedle, where: str) -> None:
    for name in ("control", "tip", "cut_point"):
        np.testing.assert_allclose(getattr(a.state, name), getattr(b.state, name), rtol=0, atol=POSITION_M,
                                   err_msg=f"{where}: {name}")
    la, pa = a.cut_path_points()
    lb, pb = b.cut_path_points()
    assert len(la) == len(lb), f"{where}: cut path nodes {len(la)} vs {len(lb)}"
    np.testing.assert_allclose(pa, pb, rtol=0, atol=POSITION_M, err_msg=f"{where}: cut path")
    np.testing.assert_allclose(a._factors, b._factors, rtol=FACTOR_REL, err_msg=f"{where}: stiffening factors")


def test_kernel_follows_the_python_plant(chiba, layered):
    a, b = _pair(chiba, layered)
    rng = np.random.default_rng(7)
    p, R = a.initial_pose()
    for k in range(360):
        t = k / 30.0
        p = p + 5e-3 / 30.0 * R[:, 2] + np.r_[rng.normal(0.0, 1e-5, 2), 0.0]
        if k == 200:  # several cut segments in one update
            p = p + 4e-3 * R[:, 2]
        if k == 250:  # an advance with a change of rotation
            R = exp_so3(np.array([2e-3, 0.0, 0.0])) @ R
            p = p + 1.5e-3 * R[:, 2]
        for m in (a, b):
            m.move_tissue(*_placement(t))
            m.update(p, R)
            if k % 3 == 2:
                m.relax(0.1)
        _assert_close(a, b, f"step {k}")
    assert a.state.inserted_length_m > 0.06  # the sequence went deep, through all three layers
    assert np.all(a._factors >= 1.0) and np.max(a._factors) > 1.0 + 1e-3  # the springs did stiffen


def test_reset_forgets_creep_and_stiffening_in_both(chiba, layered):
    a, b = _pair(chiba, layered)
    p, R = a.initial_pose()
    for m in (a, b):
        m.move_tissue(*_placement(1.0))
        for k in range(1, 60):
            m.update(p + k * 5e-4 * R[:, 2], R)
        m.relax(1.0)
        m.reset()
        m.move_tissue(np.eye(3), np.zeros(3))
    fresh = PlantNeedle(chiba, layered, mechanics="kernel", functions=a.functions, **PLANT)
    for m in (a, b, fresh):
        m.update(p + 0.02 * R[:, 2], R)
    _assert_close(a, fresh, "kernel after reset")
    _assert_close(b, fresh, "python after reset")


def test_translations_are_refused(chiba, gelatin, chiba_functions):
    plant = PlantNeedle(chiba, gelatin, functions=chiba_functions)
    with pytest.raises(NotImplementedError, match="move_tissue"):
        plant.points_for_offsets(np.array([0.01]), np.zeros((2, 3)))
    with pytest.raises(NotImplementedError, match="move_tissue"):
        plant.rollout_poses(np.zeros((1, 12)))
