"""The pinhole camera against OpenCV's model written out by hand, its Jacobian against finite differences, its
rays against its projection, and the default rig's geometry."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.vision.camera import PinholeCamera, StereoRig, default_rig, look_at

RIG = default_rig()
#: Points around the needle's workspace: laterally ±1 cm, from 4 cm above the surface to 10.5 cm deep, m.
POINTS = np.column_stack([np.linspace(-0.01, 0.01, 9), np.linspace(0.008, -0.008, 9), np.linspace(-0.04, 0.105, 9)])


def _opencv_model(cam: PinholeCamera, X: np.ndarray) -> np.ndarray:
    """OpenCV's documented pinhole model with k1 k2 p1 p2 k3 (calib3d docs), written out independently."""
    k1, k2, p1, p2, k3 = cam.dist
    Xc = X @ cam.R.T + cam.t
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.column_stack([cam.K[0, 0] * xd + cam.K[0, 2], cam.K[1, 1] * yd + cam.K[1, 2]])


@pytest.mark.parametrize("which", ["front", "side"])
def test_projection_is_opencvs_model(which):
    cam = getattr(RIG, which)
    # the same formula evaluated two ways in double precision: 1e-9 px (pixel values ~500, a few ulps each)
    np.testing.assert_allclose(cam.project(POINTS), _opencv_model(cam, POINTS), rtol=0, atol=1e-9)


@pytest.mark.parametrize("which", ["front", "side"])
def test_projection_jacobian_is_the_finite_difference(which):
    cam = getattr(RIG, which)
    h = 1e-6  # m: central differences err by O(h²) ~ 1e-12 relative; round-off 1e-9 px / 1e-6 m = 1e-3 px/m
    num = np.stack([(cam.project(POINTS + h * e) - cam.project(POINTS - h * e)) / (2 * h) for e in np.eye(3)],
                   axis=2)
    J = cam.project_jacobian(POINTS)
    # entries are ~4000 px/m (1600 px / 0.4 m); 1e-6 relative covers round-off and OpenCV's float Jacobian
    np.testing.assert_allclose(J, num, rtol=0, atol=4e-3)


@pytest.mark.parametrize("which", ["front", "side"])
def test_a_ray_through_a_pixel_projects_back_onto_it(which):
    cam = getattr(RIG, which)
    px = np.array([[0.5, 0.5], [320.0, 240.0], [639.0, 10.0], [17.25, 470.75]])
    o, d = cam.rays(px)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-15, atol=0)
    # undistortion is iterative in OpenCV: 1e-6 px (measured 3e-10)
    np.testing.assert_allclose(cam.project(o + 0.4 * d), px, rtol=0, atol=1e-6)


def test_default_rig_films_the_needle_as_in_the_paper():
    front, side = RIG.cameras
    assert front.size_px == side.size_px == (640, 480)
    # front looks along +x, side along +y; both put the insertion depth z along the image columns
    np.testing.assert_allclose(front.R[2], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(side.R[2], [0, 1, 0], atol=1e-15)
    for cam in RIG.cameras:
        np.testing.assert_allclose(cam.R[0], [0, 0, 1], atol=1e-15)
        # 0.25 mm per pixel at the insertion axis (0.40 m / 1600 px, the two focal lengths averaged)
        assert cam.pixel_size_m([0.0, 0.0, 0.03]) == pytest.approx(2.5e-4, rel=5e-3)
        u = cam.project(np.array([[0.0, 0.0, -0.045], [0.0, 0.0, 0.105]]))[:, 0]
        assert 0 < u[0] < 40 and 600 < u[1] < 640  # the view covers z from -5 to 11 cm
    R, T = RIG.relative_pose()
    np.testing.assert_allclose(R @ front.R, side.R, atol=1e-15)
    np.testing.assert_allclose(R @ front.t + T, side.t, atol=1e-15)


def test_look_at_builds_a_right_handed_camera():
    R, t = look_at([1.0, 2.0, 3.0], [0.0, 0.0, -2.0], [1.0, 0.0, 0.5])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(R @ [1.0, 2.0, 3.0] + t, 0.0, atol=1e-15)  # the centre maps to the origin


@pytest.mark.parametrize("field, K, R", [
    ("K", [[-1600, 0, 320], [0, 1600, 240], [0, 0, 1]], np.eye(3)),
    ("K", [[1600, 5, 320], [0, 1600, 240], [0, 0, 1]], np.eye(3)),
    ("R", np.eye(3), np.diag([1.0, 1.0, -1.0])),
    ("R", np.eye(3), np.eye(3) * 1.01),
])
def test_bad_camera_parameters_name_the_field(field, K, R):
    K = np.array(K, float) if field == "K" else np.array([[1600, 0, 320], [0, 1600, 240], [0, 0, 1]], float)
    with pytest.raises(ParameterError, match=field):
        PinholeCamera(K, np.zeros(5), R, np.zeros(3))


def test_non_finite_values_and_wrong_shapes_are_refused():
    K = np.array([[1600, 0, 320], [0, 1600, 240], [0, 0, 1]], float)
    with pytest.raises(ParameterError, match="dist"):
        PinholeCamera(K, [0, 0, 0, np.nan, 0], np.eye(3), np.zeros(3))
    with pytest.raises(ParameterError, match="t"):
        PinholeCamera(K, np.zeros(5), np.eye(3), np.zeros(2))
    with pytest.raises(ParameterError, match="width_px"):
        PinholeCamera(K, np.zeros(5), np.eye(3), np.zeros(3), 8, 480)
    with pytest.raises(ParameterError, match="side"):
        StereoRig(RIG.front, "camera")


def test_a_point_behind_the_camera_is_refused():
    with pytest.raises(ValueError, match="behind"):
        RIG.front.project([[-1.0, 0.0, 0.0]])
