"""Sensor effects of the synthetic cameras and LiDAR: dropouts, exposure and white balance, vignetting, noise and
motion blur, each measured against its physical model, and their wiring into `convert`."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import drivepose
from drivepose.geometry.camera import CameraModel
from drivepose.progress import NullProgress

pytest.importorskip("open3d")
pytest.importorskip("trimesh")

from drivepose_adapters.synthetic import Config, SyntheticAdapter, build, render
from drivepose_adapters.synthetic import adapter as adapter_module
from drivepose_adapters.synthetic import sensor_effects as fx
from drivepose_adapters.synthetic.config import Realism, resolve

CAMERA_EFFECTS = dict(exposure_changes=True, vignetting=True, sensor_noise=True, motion_blur=True)


def pinhole(width: int, height: int, hfov_deg: float) -> CameraModel:
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return CameraModel(width, height, np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]))


def translation(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


# --- LiDAR ----------------------------------------------------------------------------------------------------------
class ConstantReflectivity:
    """A stand-in for `Shader`: every surface has the same LiDAR reflectivity."""

    def __init__(self, reflectivity: float):
        self.reflectivity = reflectivity

    def albedo(self, obj, local, points):
        n = len(obj)
        return np.full((n, 3), 0.5, np.float32), np.full(n, self.reflectivity, np.float32)


def plane_scene(vertices) -> render.MeshScene:
    V = np.asarray(vertices, float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    return render.MeshScene(V, F, V, np.zeros(2, np.int64))


def kept_by_range(renderer, directions, height_m, max_range_m, seed=0):
    """(ranges of all returns, ranges of the recorded ones) of one sweep from `height_m` above the origin."""
    T = translation(0.0)
    T[2, 3] = height_m
    every = renderer.render_lidar(directions, T, max_range_m)
    kept = renderer.render_lidar(directions, T, max_range_m, dropout_rng=np.random.default_rng(seed))
    return np.linalg.norm(every[:, :3], axis=1), np.linalg.norm(kept[:, :3], axis=1)


def test_dark_road_fades_out_with_range_and_grazing_incidence():
    # asphalt (8 %) seen from 1.8 m by a 120 m LiDAR: received power 0.08 * (1.8 / r) / r^2, 50 % at about 44 m
    ground = plane_scene([[-300, -300, 0], [300, -300, 0], [300, 300, 0], [-300, 300, 0]])
    renderer = render.Renderer(ground, ConstantReflectivity(0.08), shadows=False)
    directions = render.lidar_directions(400, 360, -20.0, -0.6)
    every, kept = kept_by_range(renderer, directions, 1.8, 120.0)

    def kept_fraction(lo, hi):
        n_all = ((every >= lo) & (every < hi)).sum()
        assert n_all > 2000
        return ((kept >= lo) & (kept < hi)).sum() / n_all

    r50 = (0.08 * 1.8 * (fx.LIDAR_REFERENCE_RANGE_FACTOR * 120.0) ** 2 / fx.LIDAR_REFERENCE_REFLECTIVITY) ** (1 / 3)
    assert 40 < r50 < 48
    assert kept_fraction(5, 20) == pytest.approx(0.99, abs=0.005)  # only the random misses
    assert kept_fraction(r50 - 3, r50 + 3) == pytest.approx(0.5, abs=0.12)
    assert kept_fraction(80, 120) < 0.15


def test_dark_wall_at_normal_incidence_keeps_its_returns():
    # the same 8 % surface facing the sensor at 60 m: 25x the power of the grazing road there
    wall = plane_scene([[60, -200, -200], [60, 200, -200], [60, 200, 200], [60, -200, 200]])
    renderer = render.Renderer(wall, ConstantReflectivity(0.08), shadows=False)
    directions = render.lidar_directions(200, 2000, -5.0, 5.0)
    every, kept = kept_by_range(renderer, directions, 0.0, 120.0)
    forward = every < 61  # rays straight at the wall (larger angles hit it further away, more obliquely)
    assert forward.sum() > 10000
    dropped = 1 - (kept < 61).sum() / forward.sum()
    # 1 % random misses and the soft threshold's tail: power ratio (0.1 / 240^2) / (0.08 / 60^2) = 0.078
    expected = 1 - 0.99 / (1 + ((0.1 / 240**2) / (0.08 / 60**2)) ** 2)
    assert expected == pytest.approx(0.016, abs=0.001)
    assert dropped == pytest.approx(expected, abs=0.004)


def test_detection_probability_is_monotonic_in_reflectivity_cosine_and_range():
    p = fx.lidar_detection_probability
    r = np.array([5.0, 40.0, 80.0, 200.0])
    assert np.all(np.diff(p(np.full(4, 0.1), np.full(4, 0.2), r, 120.0)) < 0)
    assert p(np.array([0.5]), np.array([1.0]), np.array([60.0]), 120.0) > p(np.array([0.05]), np.array([1.0]),
                                                                           np.array([60.0]), 120.0)
    assert p(np.array([0.1]), np.array([1.0]), np.array([150.0]), 120.0) > p(np.array([0.1]), np.array([0.05]),
                                                                            np.array([150.0]), 120.0)
    assert p(np.array([1.0]), np.array([1.0]), np.array([1.0]), 120.0) == pytest.approx(1 - fx.LIDAR_RANDOM_MISS)


# --- cameras: exposure, white balance, vignetting, noise -------------------------------------------------------------
def test_exposure_is_smooth_within_its_range_and_differs_per_camera():
    tau = fx._CURVE_GRID
    times = np.round(tau * 2e9).astype(np.int64)
    curves = []
    for camera in range(3):
        exposure = fx.Exposure(np.random.default_rng([0, camera]), 0, int(2e9))
        gains = np.array([exposure.gains(t) for t in times])
        green = gains[:, 1]
        assert green.min() >= 0.75 - 1e-6 and green.max() <= 1.3 + 1e-6
        assert np.isclose(green.min(), 0.75, atol=1e-5) or np.isclose(green.max(), 1.3, atol=1e-5)
        assert np.abs(np.diff(np.log(green))).max() < 0.05  # smooth: no jumps between nearby images
        white_balance = gains[:, [0, 2]] / green[:, None]
        assert np.all(np.abs(white_balance - 1) <= 0.04 + 1e-6)
        assert white_balance.std(axis=0).min() > 1e-3  # drifting
        curves.append(green)
    assert np.abs(curves[0] - curves[1]).max() > 0.05


def test_vignetting_falls_off_as_the_cosine_of_the_off_axis_angle():
    wide, narrow = pinhole(192, 108, 90.0), pinhole(192, 108, 40.0)
    ratios = []
    for camera in (wide, narrow):
        rays = render.CameraRays.of(camera, 1)
        effects = fx.CameraEffects(camera, rays.centre, vignette=fx.vignetting(rays.centre, 108, 192))
        flat = np.full((108, 192, 3), 0.5, np.float32)
        out = effects.apply(flat, np.full((108, 192), np.inf, np.float32), 0, np.eye(4), None, None)
        corner = out[0, 0, 0] / out[54, 96, 0]
        x = np.array([(0 - camera.K[0, 2]) / camera.K[0, 0], (0 - camera.K[1, 2]) / camera.K[1, 1]])
        assert corner == pytest.approx(1 / np.sqrt(1 + x @ x), rel=1e-3)  # cos(theta) at the corner pixel
        ratios.append(corner)
    assert 0.6 < ratios[0] < 0.8  # 20-40 % at the corners of a wide lens
    assert ratios[1] > 0.9  # little for a narrow one


def test_noise_is_shot_and_read_noise_of_realistic_size():
    rng = np.random.default_rng(1)
    levels = (0.05, 0.5, 0.9)
    sigma = []
    for level in levels:
        flat = np.full((200, 200, 3), level, np.float32)
        noisy = fx.add_sensor_noise(flat, rng)
        assert noisy.dtype == np.float32
        assert abs(noisy.mean() - level) < 1e-3
        sigma.append(noisy.std())
    assert 0.01 < sigma[1] < 0.02  # 1-2 % of full scale in mid-grey
    assert sigma[0] < sigma[1] < sigma[2]
    assert sigma[2] ** 2 == pytest.approx(fx.NOISE_SHOT * 0.9 + fx.NOISE_READ, rel=0.05)


# --- cameras: motion blur ---------------------------------------------------------------------------------------------
def edge_image(vertical: bool) -> np.ndarray:
    img = np.full((60, 80, 3), 0.2, np.float32)
    if vertical:
        img[:, 40:] = 0.8
    else:
        img[30:] = 0.8
    return img


@pytest.mark.parametrize("vertical", [True, False])
def test_motion_blur_spreads_an_edge_over_the_displacement(vertical):
    img = edge_image(vertical)
    length = 6.0
    flow = np.tile(np.array([[length, 1.0]] if vertical else [[1.0, length]], np.float32), (60 * 80, 1))
    out = fx.motion_blur(img, flow)
    profile = out[30, :, 0] if vertical else out[:, 40, 0]
    ramp = np.flatnonzero((profile > 0.2 + 1e-4) & (profile < 0.8 - 1e-4))
    assert len(ramp) == pytest.approx(length, abs=1)  # a box of 6 px: 6 intermediate pixels
    assert np.all(np.diff(profile) >= -1e-6)
    # a linear ramp: steps of 0.6 / 6 between the ramp's pixels
    assert np.allclose(np.diff(profile[ramp]), 0.6 / length, atol=0.01)
    assert profile.sum() == pytest.approx((img[30, :, 0] if vertical else img[:, 40, 0]).sum(), rel=1e-5)


def test_sub_pixel_motion_leaves_the_image_unchanged():
    img = np.random.default_rng(0).random((40, 50, 3), dtype=np.float32)
    flow = np.tile(np.array([[0.45, -0.3]], np.float32), (40 * 50, 1))
    assert np.array_equal(fx.motion_blur(img, flow), img)


def test_image_motion_is_the_static_scene_flow():
    camera = pinhole(64, 48, 60.0)
    rays = render.CameraRays.of(camera, 1)
    depth = np.full((48, 64), 5.0, np.float32)
    depth[:10] = np.inf  # sky
    # the camera moves 2 cm to the right (+x) during the exposure: near points move left by f * 0.02 / z
    flow = fx.image_displacement(camera, rays.centre, depth, np.eye(4), translation(-0.01), translation(0.01))
    flow = flow.reshape(48, 64, 2)
    assert np.allclose(flow[10:, :, 0], -camera.K[0, 0] * 0.02 / 5.0, atol=1e-3)
    assert np.allclose(flow[10:, :, 1], 0.0, atol=1e-3)
    assert np.allclose(flow[:10], 0.0, atol=1e-6)  # directions do not move under a translation


# --- wiring -------------------------------------------------------------------------------------------------------
def test_linear_render_is_the_image_before_rounding_with_centre_depth():
    model = build(resolve(Config(preset="tiny", frames=4, length_m=2.0, cameras=1)))
    renderer = adapter_module._renderer(model)
    sensor = next(s for s in model.sensors if s.kind == "camera")
    rays = render.CameraRays.of(sensor.camera, model.config.supersample)
    T = model.ground_truth.T_world_from_sensor(sensor.name, model.camera_ns[sensor.name][:1])[0]
    for adaptive in (True, False):
        image = renderer.render_camera(rays, T, None, adaptive)
        linear, depth = renderer.render_camera(rays, T, None, adaptive, linear=True)
        assert linear.dtype == np.float32 and depth.shape == image.shape[:2]
        assert np.array_equal(fx.quantise(linear), image)
        assert np.isinf(depth).any() and np.isfinite(depth).mean() > 0.5  # sky and street
        hits = renderer.intersect(T[:3, 3], rays.centre @ T[:3, :3].T.astype(np.float32))
        np.testing.assert_allclose(depth.ravel(), hits.t, rtol=1e-5)  # z-depth: the rays are unit-z


def convert(out: Path, **realism) -> drivepose.Scene:
    config = Config(preset="tiny", frames=4, length_m=2.0, cameras=2, threads=realism.pop("threads", 1),
                    realism=Realism(**realism))
    SyntheticAdapter(config).convert(None, None, out, NullProgress())
    return drivepose.open_scene(out)


def images(scene) -> list[np.ndarray]:
    return [scene.load_image(camera, i).astype(np.float32) for camera in scene.cameras()
            for i in range(len(scene.frames(camera)))]


def scans(scene) -> list[np.ndarray]:
    lidar = scene.reference_sensor
    return [scene.load_points(lidar, i) for i in range(len(scene.frames(lidar)))]


def files(scene) -> dict[str, bytes]:
    return {str(p.relative_to(scene.path)): p.read_bytes() for p in sorted(scene.path.rglob("*"))
            if p.is_file() and p.name != "scene.json"}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_sensor_effects")
    return {
        "off": convert(root / "off"),
        "on": convert(root / "on", lidar_dropouts=True, **CAMERA_EFFECTS),
        "on_threads": convert(root / "on_threads", threads=2, lidar_dropouts=True, **CAMERA_EFFECTS),
        "short_shutter": convert(root / "short", motion_blur=True, exposure_time_ms=0.2),
        "long_shutter": convert(root / "long", motion_blur=True, exposure_time_ms=80.0),
    }


def test_effects_are_deterministic_and_independent_of_threads(scenes):
    assert files(scenes["on"]) == files(scenes["on_threads"])


def test_effects_change_the_recordings_not_the_ground_truth(scenes):
    off, on = scenes["off"], scenes["on"]
    for name in ("ground_truth", "original"):
        a, b = off.pose_set(name), on.pose_set(name)
        assert np.array_equal(a.trajectory.T_world_from_x, b.trajectory.T_world_from_x)
        assert all(np.array_equal(a.extrinsics[k], b.extrinsics[k]) for k in a.extrinsics)
    # LiDAR: about 1 % of the returns of a short street dropped, never one added
    n_off, n_on = (np.array([len(p) for p in scans(s)]) for s in (off, on))
    assert np.all(n_on < n_off)
    assert 0.003 < 1 - n_on.sum() / n_off.sum() < 0.05
    # cameras: the brightness ratio follows each camera's own exposure curve; noise makes flat areas grainy
    ratios = np.array([b.mean() / a.mean() for a, b in zip(images(off), images(on))]).reshape(2, -1)
    assert np.all((ratios > 0.55) & (ratios < 1.35))
    assert np.abs(ratios[0] - ratios[1]).max() > 0.01
    assert all(np.abs(b - a).mean() > 1.0 for a, b in zip(images(off), images(on)))


def test_shutter_time_sets_the_blur(scenes):
    off = images(scenes["off"])
    # 0.2 ms: under a tenth of a pixel of motion at this resolution, the images stay byte-identical
    assert all(np.array_equal(a, b) for a, b in zip(off, images(scenes["short_shutter"])))

    def sharpness(img):  # mean absolute gradient
        return np.abs(np.diff(img, axis=0)).mean() + np.abs(np.diff(img, axis=1)).mean()

    long = images(scenes["long_shutter"])
    assert all(sharpness(b) < 0.97 * sharpness(a) for a, b in zip(off, long))


def test_description_lists_the_effects_that_are_on():
    import json

    on = fx.describe(resolve(Config(preset="waymo-tiny")).realism)
    assert all(on[name] is not None for name in ("lidar_dropouts", "motion_blur", "exposure_changes", "vignetting",
                                                 "sensor_noise"))
    assert on["motion_blur"]["exposure_time_ms"] == 4.0
    json.dumps(on)
    assert all(v is None for v in fx.describe(resolve(Config(preset="tiny")).realism).values())
