"""The plant's tissue: the displacement field, and the plant needle's relaxing and stiffening springs.

References: exact identities of the affine field; rotation equivariance of the mechanics (a rotated world
gives the rotated needle); the fixed points the creep and the stiffening iterations must reach; the linear
model as the limit of both.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpc_needle.model.needle_model import NeedleModel
from mpc_needle.sim.motion_profiles import MotionProfile
from mpc_needle.sim.plant_draw import PlantDraw
from mpc_needle.sim.plant_needle import PlantNeedle
from mpc_needle.sim.tissue_field import TissueField

ZERO = PlantDraw(0.0, 0.0, 0.0, (1.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0, (), (3000.0,), 1.0, 1.0, 1.0, 0.0,
                 (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0)


def _profile() -> MotionProfile:
    t = np.linspace(0.0, 10.0, 11)
    off = np.zeros((11, 3))
    off[:, 0] = 1e-3 * np.sin(t)
    off[:, 1] = 2e-3 * (t / 10.0)
    return MotionProfile("test", t, off, {})


def test_a_field_without_effects_is_the_translation():
    f = TissueField(_profile(), ZERO, np.zeros(3), [0.0, 0.0, 1.0])
    for t in (0.0, 2.5, 7.0):
        M, b = f.affine(t)
        np.testing.assert_array_equal(M, np.eye(3))
        np.testing.assert_array_equal(b, _profile().at(t))


def test_depth_gradient_rotation_and_axial_motion():
    prof = _profile()
    grad = TissueField(prof, replace(ZERO, depth_gradient_per_m=4.0), np.zeros(3), [0.0, 0.0, 1.0])
    x = np.array([[0.0, 0.0, 0.0], [0.01, -0.02, 0.1]])
    a = prof.at(5.0)
    # 10 cm deep the lateral amplitude is 1 + 4 * 0.1 = 1.4 times the surface's (exact up to rounding)
    np.testing.assert_allclose(grad.displace(x, 5.0) - x, [a, 1.4 * a], atol=1e-18)
    rot = TissueField(prof, replace(ZERO, rotation_normal_rad=0.02, rotation_lateral_rad=-0.01, axial_m=5e-4),
                      np.zeros(3), [0.0, 0.0, 1.0])
    for t in (3.0, 10.0):
        M, b = rot.affine(t)
        phi = rot.phase(t)
        assert 0.0 <= phi <= 1.0
        np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-15)  # a rotation: no strain
        assert np.linalg.det(M) == pytest.approx(1.0, abs=1e-15)
        # the two turns compose to at most their sum, at least their difference (of phi times the drawn angles)
        angle = Rotation.from_matrix(M).magnitude()
        assert 0.01 * phi - 1e-12 <= angle <= 0.03 * phi + 1e-12
        # the surface point moves by the lateral translation plus the axial motion along the normal
        np.testing.assert_allclose(rot.displace(np.zeros(3), t), prof.at(t) + [0.0, 0.0, 5e-4 * phi], atol=1e-18)
    assert rot.phase(10.0) == pytest.approx(1.0)


def _insert(model, poses):
    for p, R in poses:
        model.update(p, R)
    return model.state


def _poses(model, depth=0.05, shift=0.0, steps=50):
    p0, R = model.initial_pose()
    out = [(p0 + (depth * k / steps) * R[:, 2], R) for k in range(1, steps + 1)]
    if shift:
        out.append((out[-1][0] + [0.0, shift, 0.0], R))
    return out


def test_without_effects_the_plant_needle_is_the_model(chiba, gelatin, chiba_functions):
    ref = NeedleModel(chiba, gelatin, functions=chiba_functions, mechanics="python")
    plant = PlantNeedle(chiba, gelatin, functions=chiba_functions)
    plant.move_tissue(np.eye(3), np.zeros(3))
    poses = _poses(ref, shift=2e-3)
    a, b = _insert(ref, poses), _insert(plant, poses)
    # the identity map is exact in floating point (products by 1, sums with 0): bitwise equal
    np.testing.assert_array_equal(a.control, b.control)


def test_a_rotated_world_gives_the_rotated_needle(chiba, gelatin, chiba_functions):
    """Tissue and base turned by the same Q about the surface point: the needle is Q times the unturned one."""
    Q = Rotation.from_rotvec([0.02, -0.015, 0.3]).as_matrix()
    flat = PlantNeedle(chiba, gelatin, functions=chiba_functions)
    turned = PlantNeedle(chiba, gelatin, functions=chiba_functions)
    turned.move_tissue(Q, np.zeros(3))  # the surface point is the origin: b = s0 - Q s0 = 0
    poses = _poses(flat, shift=1.5e-3)
    a = _insert(flat, poses)
    b = _insert(turned, [(Q @ p, Q @ R) for p, R in poses])
    # rounding of the rotated arithmetic only: the tip is ~0.1 m from the origin, so 1e-12 m is 1e-11 relative
    np.testing.assert_allclose(b.control, a.control @ Q.T, atol=1e-12)
    np.testing.assert_allclose(b.tip, Q @ a.tip, atol=1e-12)


def test_the_creep_reaches_its_fixed_point_and_relieves_the_tissue(chiba, gelatin, chiba_functions):
    tau, f = 2.0, 0.5
    elastic = PlantNeedle(chiba, gelatin, functions=chiba_functions)
    creep = PlantNeedle(chiba, gelatin, functions=chiba_functions, relaxation_time_s=tau, relaxed_fraction=f)
    poses = _poses(elastic, depth=0.06, shift=2e-3)
    _insert(elastic, poses)
    _insert(creep, poses)
    p, R = poses[-1]
    for _ in range(200):  # 40 s = 20 tau in 0.2 s steps
        creep.update(p, R)
        creep.relax(0.2)
    creep.update(p, R)
    cp = creep.cut_path
    x = creep._to_rest(creep.points(creep.state.free_length_m + cp.l))
    _, tans = cp.sample(cp.l)
    t = tans / np.linalg.norm(tans, axis=1, keepdims=True)
    d = x - cp.points
    d -= np.sum(d * t, axis=1, keepdims=True) * t
    q = creep._creep_at_nodes()
    # after 20 tau the creep is f times the needle's offset from the path at every node (e^-20 of the start left,
    # and one 0.2 s step of lag: 1e-3 of the largest creep)
    assert np.max(np.linalg.norm(q - f * d, axis=1)) < 1e-3 * np.max(np.linalg.norm(q, axis=1)) + 1e-9
    assert np.max(np.linalg.norm(q, axis=1)) > 1e-5  # the shifted needle did move its path
    # the relaxed path is closer to the needle: the needle's largest offset from its rest path falls
    def offset(model):
        l, P = model.cut_path_points()
        return np.max(np.linalg.norm(model.points(model.state.free_length_m + l[:-1]) - P[:-1], axis=1))
    assert offset(creep) < offset(elastic)


def _station_offsets(model):
    z, sl = model._z, model._sl
    s = model.regular_stations_m
    x = model.basis.evaluate(model.state.control, np.clip(s, 0.0, model.needle.length_m), model.needle.length_m)
    target = z[sl["cut_points"]].reshape(-1, 3)
    tan = z[sl["cut_tangents"]].reshape(-1, 3)
    tan = tan / np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    d = x - target
    d -= np.sum(d * tan, axis=1, keepdims=True) * tan
    return np.linalg.norm(d, axis=1)


def test_stiffening_springs_reach_their_fixed_point(chiba, gelatin, chiba_functions):
    linear = PlantNeedle(chiba, gelatin, functions=chiba_functions)
    stiff = PlantNeedle(chiba, gelatin, functions=chiba_functions, stiffening_d0_m=1e-3, iterations=12)
    poses = _poses(linear, depth=0.06, shift=3e-3)
    _insert(linear, poses)
    _insert(stiff, poses)
    d = _station_offsets(stiff)
    k = stiff._z[stiff._sl["stiffness_regular"]]
    k_lin = linear._z[linear._sl["stiffness_regular"]]
    inside = k_lin > 0
    # K = K_T (1 + (d/d0)^2) of the solved shape, to the iteration's convergence (relative 1e-4 after 12 solves)
    np.testing.assert_allclose(k[inside], k_lin[inside] * (1.0 + (d[inside] / 1e-3) ** 2), rtol=1e-4)
    assert np.max(d) > 0.3e-3  # the springs did stiffen (factor > 1.09 somewhere)
    # stiffer springs hold the needle closer to its path
    assert np.max(d) < np.max(_station_offsets(linear))
    # a very large d0 is the linear tissue
    soft = PlantNeedle(chiba, gelatin, functions=chiba_functions, stiffening_d0_m=1e3, iterations=3)
    _insert(soft, poses)
    np.testing.assert_allclose(soft.state.control, linear.state.control, atol=1e-12)
    assert math.isfinite(float(np.sum(stiff.state.control)))
