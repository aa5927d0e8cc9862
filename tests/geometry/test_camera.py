"""Camera models: project/unproject round trips, distortion, pixel conventions, scaling."""
from __future__ import annotations

import numpy as np
import pytest

from drivepose.errors import DriveposeError
from drivepose.geometry.camera import CameraModel

K = np.array([[500.0, 0.0, 319.5], [0.0, 480.0, 239.5], [0.0, 0.0, 1.0]])
DIST = {"k1": -0.28, "k2": 0.07, "p1": 1e-3, "p2": -5e-4, "k3": -0.01}


def cameras():
    return [CameraModel(640, 480, K, "pinhole"), CameraModel(640, 480, K, "opencv", DIST),
            CameraModel(640, 480, np.array([[500.0, 2.0, 320.0], [0, 480.0, 240.0], [0, 0, 1]]), "pinhole")]


@pytest.mark.parametrize("cam", cameras(), ids=["pinhole", "opencv", "skew"])
def test_unproject_project_round_trip(cam):
    uv = cam.pixel_centers(stride=7)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays[:, 2], 1.0)
    depth = np.linspace(0.5, 80.0, len(rays))[:, None]
    uv2, in_front = cam.project(rays * depth)
    assert in_front.all()
    np.testing.assert_allclose(uv2, uv, atol=1e-6)


@pytest.mark.parametrize("cam", cameras(), ids=["pinhole", "opencv", "skew"])
def test_project_unproject_round_trip(cam):
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), np.ones(200)] * rng.uniform(1, 50, (200, 1))
    uv, in_front = cam.project(p)
    assert in_front.all()
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays * p[:, 2:], p, atol=1e-7 * 50)


def test_pinhole_projection_by_hand():
    cam = CameraModel(640, 480, K)
    uv, ok = cam.project(np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0]]))
    np.testing.assert_allclose(uv, [[319.5, 239.5], [319.5 + 250.0, 239.5 - 120.0]])
    assert ok.all()


def test_points_behind_are_flagged():
    cam = CameraModel(640, 480, K)
    _, ok = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.1, 0.0, 1e-3]]))
    assert ok.tolist() == [False, False, True]


def test_distortion_matches_opencv_formula():
    cam = CameraModel(640, 480, K, "opencv", DIST)
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    k1, k2, p1, p2, k3 = (DIST[k] for k in ("k1", "k2", "p1", "p2", "k3"))
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    expected = [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y]
    np.testing.assert_allclose(cam.distort(np.array([[x, y]]))[0], expected, rtol=1e-14)
    np.testing.assert_allclose(cam.undistort(cam.distort(np.array([[x, y]]))), [[x, y]], atol=1e-10)
    assert cam.is_distorted
    assert not CameraModel(640, 480, K, "opencv", {"k1": 0.0}).is_distorted
    assert not CameraModel(640, 480, K, "opencv").is_distorted


def test_unknown_model_and_keys():
    with pytest.raises(DriveposeError, match="unknown camera model"):
        CameraModel(640, 480, K, "fisheye")
    with pytest.raises(DriveposeError, match="unknown distortion keys"):
        CameraModel(640, 480, K, "opencv", {"k4": 0.1})


def test_in_image_and_pixel_centers():
    cam = CameraModel(4, 3, K)
    c = cam.pixel_centers()
    assert c.shape == (12, 2)
    np.testing.assert_array_equal(c[:5], [[0, 0], [1, 0], [2, 0], [3, 0], [0, 1]])
    assert cam.in_image(c).all()
    edge = np.array([[-0.5, 0.0], [-0.51, 0.0], [3.49, 2.49], [3.5, 0.0], [0.0, 2.5]])
    assert cam.in_image(edge).tolist() == [True, False, True, False, False]
    assert cam.pixel_centers(stride=2).shape == (4, 2)


@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0])
def test_scaled_keeps_pixel_areas_aligned(factor):
    cam = CameraModel(640, 480, K, "opencv", DIST)
    small = cam.scaled(factor)
    assert (small.width, small.height) == (round(640 * factor), round(480 * factor))
    assert small.K[0, 0] == pytest.approx(500.0 * factor) and small.K[1, 1] == pytest.approx(480.0 * factor)
    assert small.distortion == DIST and small.model == "opencv"
    # a 3D point lands at the same place relative to the image corners (pixel-area alignment)
    p = np.array([[0.4, -0.3, 3.0], [0.0, 0.0, 1.0]])
    uv, _ = cam.project(p)
    uv_small, _ = small.project(p)
    np.testing.assert_allclose(uv_small, (uv + 0.5) * factor - 0.5, atol=1e-9)
    # the outer image corners map to the outer image corners
    np.testing.assert_allclose(small.unproject(np.array([[-0.5, -0.5]])), cam.unproject(np.array([[-0.5, -0.5]])),
                               atol=1e-9)
    assert cam.scaled(factor).scaled(1 / factor).K == pytest.approx(cam.K)


def test_undistort_converges_at_corners_of_a_strong_lens():
    """KITTI-360 image_00-like intrinsics: OpenCV's fixed-point scheme misses the corners by hundreds of pixels."""
    K360 = np.array([[552.554261, 0.0, 682.049453], [0.0, 552.554261, 238.769549], [0.0, 0.0, 1.0]])
    cam = CameraModel(1408, 376, K360, "opencv", {"k1": -0.3441, "k2": 0.1604, "p1": 4e-4, "p2": 2.6e-4, "k3": 0.0})
    uv = np.array([[-0.5, -0.5], [1407.5, 375.5], [0.0, 375.0], [1407.0, 0.0], [700.0, 200.0]])
    uv2, ok = cam.project(cam.unproject(uv) * 10.0)
    assert ok.all()
    np.testing.assert_allclose(uv2, uv, atol=1e-8)


# KITTI-360 image_02.yaml-like MEI parameters (xi > 1: the field of view passes 180°)
MEI = {"xi": 2.2134047507854890, "k1": 0.01676361, "k2": 1.6548785, "p1": 4.2059e-4, "p2": 4.2323e-4}
K_MEI = np.array([[1336.3220825849971, 0.0, 716.9], [0.0, 1335.8, 705.8], [0.0, 0.0, 1.0]])


def fisheye():
    return CameraModel(1400, 1400, K_MEI, "mei", MEI)


def mei_by_formula(p, xi, k1, k2, p1, p2, K):
    """Mei & Rives: unit sphere, plane from (0, 0, -xi), radial-tangential, K (written out independently)."""
    s = p / np.linalg.norm(p, axis=1, keepdims=True)
    x, y = s[:, 0] / (s[:, 2] + xi), s[:, 1] / (s[:, 2] + xi)
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.c_[K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]]


def test_mei_matches_the_unified_model_formula():
    cam = fisheye()
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3)) * rng.uniform(0.5, 40, (500, 1))
    uv, ok = cam.project(p)
    assert ok.any() and not ok.all()  # some directions are past the fold at z_s = -1 / xi
    np.testing.assert_allclose(uv[ok], mei_by_formula(p[ok], K=K_MEI, **MEI), rtol=1e-12)
    s_z = p[:, 2] / np.linalg.norm(p, axis=1)
    np.testing.assert_array_equal(ok, s_z > -1 / MEI["xi"])


def test_mei_round_trip_over_the_whole_image():
    """Every pixel (and the image corners) that has a ray projects back onto itself to 0.01 px; the pixels without
    one lie outside the image circle of the model, and include the side edges' centres of no real lens."""
    cam = fisheye()
    uv = np.r_[cam.pixel_centers(stride=3), [[-0.5, -0.5], [1399.5, 1399.5], [-0.5, 700.0], [700.0, 1399.5]]]
    rays = cam.unproject(uv)
    has_ray = np.isfinite(rays).all(axis=1)
    np.testing.assert_allclose(np.linalg.norm(rays[has_ray], axis=1), 1.0)
    assert (rays[has_ray, 2] < 0).any()  # sees behind the camera plane
    uv2, ok = cam.project(rays[has_ray] * np.linspace(0.3, 90.0, has_ray.sum())[:, None])
    assert ok.all()
    err = np.linalg.norm(uv2 - uv[has_ray], axis=1)
    assert err.max() < 0.01
    # the circle inscribed in the image has a ray everywhere; the corners do not
    inscribed = np.hypot(uv[:, 0] - K_MEI[0, 2], uv[:, 1] - K_MEI[1, 2]) < 680
    assert has_ray[inscribed].all() and not has_ray[-4:-2].any()


def test_mei_project_unproject_round_trip():
    cam = fisheye()
    rng = np.random.default_rng(2)
    d = rng.normal(size=(1000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    uv, ok = cam.project(d * 7.0)
    np.testing.assert_allclose(cam.unproject(uv[ok]), d[ok], atol=1e-9)


def test_mei_scaling_keeps_the_model_and_xi_zero_is_a_pinhole():
    cam = fisheye()
    for small in (cam.scaled(0.5), cam.downscaled(4)):
        assert small.model == "mei" and small.distortion == MEI and small.is_distorted
    p = np.array([[0.4, -0.3, 3.0], [2.0, 0.1, -0.5]])
    uv, _ = cam.project(p)
    np.testing.assert_allclose(cam.scaled(0.5).project(p)[0], (uv + 0.5) * 0.5 - 0.5, atol=1e-9)
    np.testing.assert_allclose(cam.downscaled(4).project(p)[0], (uv + 0.5) / 4 - 0.5, atol=1e-9)
    pinhole = CameraModel(640, 480, K, "mei", {"xi": 0.0})
    q = np.array([[0.4, -0.3, 3.0], [0.0, 0.0, -1.0]])
    np.testing.assert_allclose(pinhole.project(q)[0][0], CameraModel(640, 480, K).project(q)[0][0], atol=1e-9)
    assert pinhole.project(q)[1].tolist() == [True, False]


def test_mei_needs_xi_and_known_keys():
    with pytest.raises(DriveposeError, match="xi"):
        CameraModel(1400, 1400, K_MEI, "mei", {"k1": 0.1})
    with pytest.raises(DriveposeError, match="unknown distortion keys.*mei"):
        CameraModel(1400, 1400, K_MEI, "mei", {**MEI, "k3": 0.1})
