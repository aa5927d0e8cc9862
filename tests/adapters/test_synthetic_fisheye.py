"""KITTI-360's side fisheyes in the synthetic scenes (`fisheyes=true`): `mei` sensors, images that agree with the
model's projection, dynamic masks that cover what moves in them, sensor effects on their image circle."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import drivepose
from drivepose.dynamic import boxes_at, camera_mask
from drivepose.errors import ConfigError
from drivepose.geometry import se3
from drivepose.progress import NullProgress

pytest.importorskip("open3d")
pytest.importorskip("trimesh")

from drivepose_adapters.synthetic import Config, SyntheticAdapter, build, render, traffic
from drivepose_adapters.synthetic import adapter as adapter_module
from drivepose_adapters.synthetic import sensor_effects as fx
from drivepose_adapters.synthetic.config import Realism, resolve

FISHEYES = ("image_02", "image_03")
SHORT = dict(frames=8, length_m=6.0, subsequence_length_m=2.5)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic_fisheye") / "scene"
    SyntheticAdapter(Config(preset="kitti360-tiny", fisheyes=True, **SHORT)).convert(None, None, out, NullProgress())
    return drivepose.open_scene(out)


@pytest.fixture(scope="module")
def model():
    """kitti360-tiny at a quarter of the native size (350x350 fisheyes), no sensor effects: exact images."""
    off = Realism(**{k: False for k in ("lidar_dropouts", "exposure_changes", "vignetting", "sensor_noise",
                                        "motion_blur", "specular", "box_errors")})
    return build(resolve(Config(preset="kitti360-tiny", fisheyes=True, image_scale=0.25, realism=off, **SHORT)))


def test_kitti360_tiny_with_fisheyes_converts_to_mei_cameras(scene):
    assert scene.cameras() == ["image_00", "image_01", *FISHEYES]
    for name in FISHEYES:
        s = scene.sensors[name]
        assert s.camera_model == "mei" and (s.width, s.height) == (140, 140)
        assert set(s.distortion) == {"xi", "k1", "k2", "p1", "p2"} and 2.0 < s.distortion["xi"] < 2.6
        assert s.K[0, 0] == pytest.approx((1336.32 if name == "image_02" else 1485.44) / 10, rel=1e-4)
        z_rig = scene.pose_set("ground_truth").extrinsics[name][:3, 2]  # looking sideways, level
        assert abs(z_rig[1]) > 0.99 and np.sign(z_rig[1]) == (1 if name == "image_02" else -1)
        assert len(scene.frames(name).timestamps_ns) == len(scene.frames("image_00").timestamps_ns)
        # every sensor effect is on: the image circle is lit, what has no ray is black
        has_ray = np.isfinite(s.camera.unproject(s.camera.pixel_centers())).all(1).reshape(140, 140)
        assert 0.05 < (~has_ray).mean() < 0.3
        for i in (0, len(scene.frames(name)) - 1):
            img = scene.load_image(name, i)
            assert (img[~has_ray] == 0).all() and (img[has_ray].max(axis=1) > 0).mean() > 0.99


def test_fisheyes_need_the_kitti360_rig_and_leave_the_presets_unchanged():
    with pytest.raises(ConfigError, match="fisheyes"):
        resolve(Config(preset="nuscenes-tiny", fisheyes=True))
    plain, with_fisheyes = (build(resolve(Config(preset="kitti360-tiny", fisheyes=f, **SHORT))) for f in (False, True))
    assert [s.name for s in plain.sensors] == ["velodyne", "image_00", "image_01"]
    for name in ("velodyne", "image_00", "image_01"):  # the perspective rig draws the same with the fisheyes on
        assert np.array_equal(plain.ground_truth.extrinsics[name], with_fisheyes.ground_truth.extrinsics[name])
        assert np.array_equal(plain.original.extrinsics[name], with_fisheyes.original.extrinsics[name])


def _landmarks(model, renderer, T_lidar):
    """World points on the static street hit by the LiDAR, with their (view-independent) colours."""
    lidar = model.rig.lidar
    dirs = render.lidar_directions(64, 512, lidar.min_elevation_deg, lidar.max_elevation_deg) @ T_lidar[:3, :3].T
    hits = renderer.intersect(T_lidar[:3, 3], dirs)
    near = hits.t[hits.hit] < 25.0
    colours = renderer.radiance(hits, dirs)[hits.hit]
    return hits.points[near].astype(np.float64), colours[near]


@pytest.mark.parametrize("name", FISHEYES)
def test_a_landmark_appears_where_the_mei_model_projects_it(model, name):
    """Colours of LiDAR-hit street points, shaded from the LiDAR, equal the fisheye image at `project`'s pixel;
    the same image read with the pose 2 deg off disagrees."""
    renderer = adapter_module._renderer(model)
    cam = next(s for s in model.sensors if s.name == name).camera
    i = 3
    T = model.ground_truth.T_world_from_sensor(name, model.camera_ns[name])[i]
    T_lidar = model.ground_truth.T_world_from_sensor("velodyne", model.camera_ns[name])[i]
    image = renderer.render_camera(render.CameraRays.of(cam, 2), T, adaptive=False).astype(float) / 255.0
    points, colours = _landmarks(model, renderer, T_lidar)

    def seen(T_world_from_camera):
        p = se3.transform_points(se3.inverse(T_world_from_camera), points)
        uv, ok = cam.project(p)
        ok &= (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 2)
        ok &= np.isfinite(cam.unproject(uv)).all(1)
        return uv, ok, p

    uv, ok, p = seen(T)
    # not occluded from the fisheye: the first hit along its ray is the point
    centre = T[:3, 3]
    to_point = points - centre
    distance = np.linalg.norm(to_point, axis=1)
    t_hit = renderer.intersect(centre, (to_point / distance[:, None]).astype(np.float32)).t
    ok &= np.abs(t_hit - distance) < 0.01 * distance + 0.02
    angle = np.degrees(np.arccos(np.clip(p[:, 2] / np.linalg.norm(p, axis=1), -1, 1)))
    assert ok.sum() > 300 and (angle[ok] > 80).sum() > 20  # landmarks near and past 90 deg off axis too
    error = np.abs(_bilinear(image, uv[ok]) - colours[ok]).mean()
    off = T @ se3.make(Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), np.zeros(3))
    uv_off, ok_off, _ = seen(off)
    both = ok & ok_off
    error_off = np.abs(_bilinear(image, uv_off[both]) - colours[both]).mean()
    assert error < 0.02 and error_off > 2 * error


def _bilinear(img, uv):
    u0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, img.shape[1] - 2)
    v0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, img.shape[0] - 2)
    a, b = (uv[:, 0] - u0)[:, None], (uv[:, 1] - v0)[:, None]
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1] + (1 - a) * b * img[v0 + 1, u0]
            + a * b * img[v0 + 1, u0 + 1])


def test_masks_cover_a_moving_object_seen_by_a_fisheye(model):
    """Pixels the moving car and pedestrians change in a fisheye image lie inside its dynamic mask (exact boxes,
    5 cm margin), over the whole drive."""
    renderer = adapter_module._renderer(model)
    seen = 0
    for name in FISHEYES:
        cam = next(s for s in model.sensors if s.name == name).camera
        rays = render.CameraRays.of(cam, 1)
        T_all = model.ground_truth.T_world_from_sensor(name, model.camera_ns[name])
        for i in range(0, len(T_all), 2):
            t = int(model.camera_ns[name][i])
            with_traffic = renderer.render_camera(rays, T_all[i], traffic.scene_at(model.moving, model.lidar_ns, t))
            without = renderer.render_camera(rays, T_all[i], None)
            changed = np.abs(with_traffic.astype(int) - without).max(axis=2) > 0
            mask = camera_mask(cam, T_all[i], boxes_at(model.boxes_exact.select(model.boxes_exact.moving), t), 0.05)
            assert not (changed & ~mask).any()
            seen += int(changed.sum())
    assert seen > 100


def test_fisheye_vignetting_and_effects_keep_the_circle_finite_and_the_outside_black(model):
    cam = next(s for s in model.sensors if s.name == "image_02").camera
    rays = render.CameraRays.of(cam, 1)
    v = fx.vignetting(rays.centre, cam.height, cam.width, fisheye=True)
    assert np.isfinite(v).all() and v.min() > 0.25 and v.max() <= 1.0
    realism = Realism(exposure_changes=True, vignetting=True, sensor_noise=True, motion_blur=True)
    t = model.camera_ns["image_02"]
    effects = fx.camera_effects(realism, cam, rays.centre, np.random.default_rng(0), int(t[0]), int(t[-1]),
                                rays.has_ray)
    T = model.ground_truth.T_world_from_sensor("image_02", t)
    shutter = model.ground_truth.T_world_from_sensor("image_02", fx.shutter_times_ns(t[2:3], 20.0, int(t[0]),
                                                                                       int(t[-1])).ravel())
    linear, depth = adapter_module._renderer(model).render_camera(rays, T[2], None, linear=True)
    out = effects.apply(linear, depth, int(t[2]), T[2], (shutter[0], shutter[1]), np.random.default_rng(1))
    assert np.isfinite(out).all() and (out[effects.no_ray] == 0).all()
    assert (out[~effects.no_ray].max(axis=1) > 0).mean() > 0.99
