"""The synthetic adapter: a tiny scene opens, its ground truth is exact and consistent across sensors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import drivepose
from drivepose.errors import ConfigError, DriveposeError
from drivepose.geometry import se3
from drivepose.progress import NullProgress

o3d = pytest.importorskip("open3d")
pytest.importorskip("trimesh")

from drivepose_adapters.synthetic import PRESETS, Config, SyntheticAdapter, build, render  # noqa: E402
from drivepose_adapters.synthetic import adapter as adapter_module  # noqa: E402
from drivepose_adapters.synthetic.config import resolve  # noqa: E402


def generate(out: Path, **fields) -> Path:
    SyntheticAdapter(Config(**{"preset": "tiny", **fields})).convert(None, None, out, NullProgress())
    return out


@pytest.fixture(scope="module")
def tiny(tiny_scene_master):
    return drivepose.open_scene(tiny_scene_master)


@pytest.fixture(scope="module")
def moving_scene(tmp_path_factory):
    """Short tiny drive with two moving cars (their LiDAR points kept) and a distorted (OpenCV) camera model."""
    out = tmp_path_factory.mktemp("synthetic_moving") / "scene"
    return drivepose.open_scene(generate(out, frames=6, length_m=4.0, moving_objects=2, distortion=True,
                                      remove_dynamic_points=False))


def mesh_scene(scene):
    mesh = o3d.t.io.read_triangle_mesh(str(scene.path / scene.metadata["synthetic"]["mesh"]["path"]))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(mesh)
    return rs


def lidar_world(scene, pose_set, i):
    lidar = scene.reference_sensor
    points = scene.load_points(lidar, i)
    T = pose_set.T_world_from_sensor(lidar, scene.frames(lidar).timestamps_ns[i])[0]
    return se3.transform_points(T, points[:, :3].astype(np.float64)), points


def bilinear(img, uv):
    u0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, img.shape[1] - 2)
    v0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, img.shape[0] - 2)
    a, b = (uv[:, 0] - u0)[:, None], (uv[:, 1] - v0)[:, None]
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1] + (1 - a) * b * img[v0 + 1, u0]
            + a * b * img[v0 + 1, u0 + 1])


def project_visible(scene, rs, pose_set, camera, i, points_world):
    """Pixels of world points in `camera` frame i under `pose_set`, and which are inside the image and not
    occluded (seen from the camera at its ground-truth pose, the mesh's hit depth equals the point's depth)."""
    cam = scene.sensors[camera].camera
    t = scene.frames(camera).timestamps_ns[i]
    T = pose_set.T_world_from_sensor(camera, t)[0]
    uv, front = cam.project(se3.transform_points(se3.inverse(T), points_world))
    inside = front & (uv[:, 0] > 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height - 1)
    T_gt = scene.pose_set("ground_truth").T_world_from_sensor(camera, t)[0]
    p_gt = se3.transform_points(se3.inverse(T_gt), points_world)
    z = np.maximum(p_gt[:, 2], 1e-6)
    dirs = (p_gt / z[:, None]) @ T_gt[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_gt[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
    t_hit = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    visible = (p_gt[:, 2] > 0) & (np.abs(t_hit - p_gt[:, 2]) < 0.01 * p_gt[:, 2] + 0.02)
    return uv, inside, visible


def cross_camera_colour_error(scene, rs, pose_set, i, cam_a="cam_front", cam_b="cam_front_left"):
    """Mean |colour difference| (0..255) between two cameras at LiDAR points both see (Lambertian scene)."""
    points, _ = lidar_world(scene, scene.pose_set("ground_truth"), i)
    uva, ina, visa = project_visible(scene, rs, pose_set, cam_a, i, points)
    uvb, inb, visb = project_visible(scene, rs, pose_set, cam_b, i, points)
    both = ina & inb & visa & visb
    ca = bilinear(scene.load_image(cam_a, i).astype(float), uva[both])
    cb = bilinear(scene.load_image(cam_b, i).astype(float), uvb[both])
    return float(np.abs(ca - cb).mean()), int(both.sum())


# --- structure ---------------------------------------------------------------------------------------------------
def test_tiny_scene_has_rig_frames_and_pose_sets(tiny):
    assert len(tiny.cameras()) >= 3 and tiny.lidars() == ["lidar_top"]
    assert tiny.reference_sensor == "lidar_top"
    assert set(tiny.pose_sets()) >= {"ground_truth", "original"}
    n = len(tiny.frames("lidar_top"))
    assert n == PRESETS["tiny"]["frames"]
    lidar_t = tiny.frames("lidar_top").timestamps_ns
    assert lidar_t.dtype == np.int64 and 1.5e18 < lidar_t[0] < 1.7e18
    gt = tiny.pose_set("ground_truth")
    np.testing.assert_array_equal(gt.trajectory.timestamps_ns, lidar_t)  # the rig trajectory is at the LiDAR rate
    offsets = []
    for cam in tiny.cameras():
        s = tiny.sensors[cam]
        assert (s.width, s.height) == (PRESETS["tiny"]["width"], PRESETS["tiny"]["height"])
        t = tiny.frames(cam).timestamps_ns
        assert len(t) == n - 1 and t[0] > lidar_t[0] and t[-1] < lidar_t[-1]
        offsets.append(np.median(t - lidar_t[:-1]))
        assert tiny.load_image(cam, 0).shape == (s.height, s.width, 3)
    assert len(set(offsets)) == len(offsets)  # every camera has its own time offset
    scan = tiny.load_points("lidar_top", 0)
    assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 1000
    assert tiny.sensors["lidar_top"].point_columns == ("x", "y", "z", "intensity")
    assert len(tiny.subsequences()) >= 2
    meta = tiny.metadata["synthetic"]
    assert (tiny.path / meta["mesh"]["path"]).is_file() and meta["seed"] == 0
    assert json.loads(json.dumps(meta)) == meta


def test_default_and_wide_presets_without_rendering():
    default = build(resolve(Config()))
    cams = [s for s in default.sensors if s.kind == "camera"]
    assert len(cams) == 3 and 160 <= cams[0].width <= 320
    assert 150 <= len(cams) * (default.config.frames - 1) <= 300
    subs = adapter_module._subsequences(default.original, default.lidar_ns, default.config.subsequence_length_m)
    assert len(subs) >= 2
    assert default.moving and default.boxes.moving.any() and (~default.boxes.moving).any()
    wide = build(resolve(Config(preset="wide")))
    assert len([s for s in wide.sensors if s.kind == "camera"]) == 6


def test_trajectory_has_curves_slope_and_speed_changes():
    m = build(resolve(Config()))
    T = m.ground_truth.trajectory.T_world_from_x
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * m.config.rate_hz
    assert np.ptp(yaw) > np.radians(5)
    assert np.ptp(T[:, 2, 3]) > 0.2
    assert speed.max() / speed.min() > 1.3
    np.testing.assert_allclose(m.ground_truth.trajectory.travelled_distance()[-1], m.config.length_m, rtol=0.05)


# --- ground truth and perturbation ---------------------------------------------------------------------------------
def test_original_is_ground_truth_perturbed_by_the_recorded_amount(tiny):
    gt, orig = tiny.pose_set("ground_truth"), tiny.pose_set("original")
    meta = tiny.metadata["synthetic"]["perturbation"]
    np.testing.assert_array_equal(orig.T_rig_from_sensor("lidar_top"), gt.T_rig_from_sensor("lidar_top"))
    assert set(meta["extrinsics"]) == set(tiny.cameras())
    for cam, rec in meta["extrinsics"].items():
        rot, trans = se3.relative_error(orig.T_rig_from_sensor(cam), gt.T_rig_from_sensor(cam))
        assert abs(rot - 2.0) < 1e-9 and abs(trans - 0.20) < 1e-9
        assert abs(rot - rec["rotation_deg"]) < 1e-9 and abs(trans - rec["translation_m"]) < 1e-9
        np.testing.assert_allclose(se3.inverse(gt.T_rig_from_sensor(cam)) @ orig.T_rig_from_sensor(cam),
                                   np.array(rec["T_delta"]), atol=1e-12)
    per_frame = np.load(tiny.path / meta["trajectory"]["per_frame"])
    d = orig.trajectory.positions - gt.trajectory.positions
    np.testing.assert_allclose(d, per_frame["drift_m"] + per_frame["jitter_m"], atol=1e-9)
    assert abs(np.linalg.norm(per_frame["drift_m"], axis=1).max() - 0.10) < 1e-9
    assert 0.005 < np.std(per_frame["jitter_m"]) < 0.04
    rot, _ = se3.relative_error(orig.trajectory.T_world_from_x, gt.trajectory.T_world_from_x)
    assert rot.max() < 1e-6  # no rotation drift by default


def test_se2_option_drops_z_roll_and_pitch_of_the_original():
    m = build(resolve(Config(preset="tiny", se2_poses=True, trajectory_rotation_drift_deg=0.5)))
    T = m.original.trajectory.T_world_from_x
    np.testing.assert_allclose(T[:, 2, 3], 0.0, atol=1e-12)
    np.testing.assert_allclose(T[:, 2, :3], np.tile([0.0, 0.0, 1.0], (len(T), 1)), atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 2], np.tile([0.0, 0.0, 1.0], (len(T), 1)), atol=1e-12)
    G = m.ground_truth.trajectory.T_world_from_x
    assert np.abs(G[:, 2, 3]).max() > 1e-3 or np.abs(G[:, 2, :2]).max() > 1e-4  # ground truth keeps them
    yaw_err = np.arctan2(T[:, 1, 0], T[:, 0, 0]) - np.arctan2(G[:, 1, 0], G[:, 0, 0])
    assert np.abs(np.angle(np.exp(1j * yaw_err))).max() < np.radians(1.0)


def test_perturbation_sizes_follow_the_config():
    m = build(resolve(Config(preset="tiny", extrinsic_rotation_deg=0.5, extrinsic_translation_m=0.03,
                             trajectory_drift_m=0.0, trajectory_jitter_m=0.0)))
    for cam in m.extrinsic_deltas:
        rot, trans = se3.relative_error(m.original.T_rig_from_sensor(cam), m.ground_truth.T_rig_from_sensor(cam))
        assert abs(rot - 0.5) < 1e-9 and abs(trans - 0.03) < 1e-9
    np.testing.assert_allclose(m.original.trajectory.T_world_from_x, m.ground_truth.trajectory.T_world_from_x,
                               atol=1e-12)


# --- sensor data consistency ---------------------------------------------------------------------------------------
def test_images_are_textured(tiny):
    for cam in tiny.cameras():
        img = tiny.load_image(cam, len(tiny.frames(cam)) // 2).astype(float)
        assert img.std() > 20  # not flat
        grad = np.abs(np.diff(img.mean(2), axis=1))
        assert (grad > 30).mean() > 0.01  # edges and corners to match
        assert (img.reshape(-1, 3).std(0) > 10).all()
    a, b = tiny.load_image("cam_front", 0), tiny.load_image("cam_front", 5)
    assert np.abs(a.astype(int) - b).mean() > 5  # the car moves


def test_lidar_points_lie_on_the_mesh(tiny):
    rs = mesh_scene(tiny)
    gt = tiny.pose_set("ground_truth")
    points = np.concatenate([lidar_world(tiny, gt, i)[0] for i in range(0, len(tiny.frames("lidar_top")), 3)])
    d = rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    # open3d's float32 closest-point query is off by up to ~2 mm on the thin pole triangles; hits are exact
    assert np.percentile(d, 99) < 2e-4 and d.max() < 5e-3
    ranges = np.linalg.norm(tiny.load_points("lidar_top", 0)[:, :3], axis=1)
    assert ranges.max() <= 80.0 + 1e-3 and ranges.min() >= 0.5


def test_lidar_depth_and_camera_colours_agree_at_ground_truth(tiny):
    rs = mesh_scene(tiny)
    gt, orig = tiny.pose_set("ground_truth"), tiny.pose_set("original")
    points, _ = lidar_world(tiny, gt, 4)
    for cam in tiny.cameras():
        _, inside, visible = project_visible(tiny, rs, gt, cam, 4, points)
        assert inside.sum() > 200 and (visible & inside).sum() / inside.sum() > 0.75  # the rest: occluded
    err_gt, n = cross_camera_colour_error(tiny, rs, gt, 4)
    err_orig, _ = cross_camera_colour_error(tiny, rs, orig, 4)
    assert n > 50
    assert err_gt < 6.0 and err_orig > 2 * err_gt


def test_moving_objects_boxes_masks_and_distortion(moving_scene):
    s = moving_scene
    boxes = s.boxes()
    assert boxes.moving.any() and (~boxes.moving).any()
    assert set(boxes.timestamps_ns) == set(s.frames("lidar_top").timestamps_ns)
    masked = [s.load_mask(cam, i).mean() for cam in s.cameras() for i in range(len(s.frames(cam)))]
    assert max(masked) > 0.005 and min(masked) < 0.5
    assert all(s.sensors[c].camera_model == "opencv" and s.sensors[c].camera.is_distorted for c in s.cameras())
    # static points lie on the static mesh; the others are inside the moving boxes
    from drivepose.dynamic import boxes_at, points_in_boxes

    rs = mesh_scene(s)
    gt = s.pose_set("ground_truth")
    off_mesh = 0
    for i, t in enumerate(s.frames("lidar_top").timestamps_ns):
        points, _ = lidar_world(s, gt, i)
        far = rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy() > 5e-3
        assert points_in_boxes(points[far], boxes_at(boxes, int(t)), 0.05).all()
        off_mesh += far.sum()
    assert off_mesh > 0
    # a distorted camera still agrees with the other cameras at ground truth
    err, n = cross_camera_colour_error(s, rs, gt, 2)
    assert n > 20 and err < 8.0


def test_dynamic_points_are_removed_by_default(tmp_path):
    s = drivepose.open_scene(generate(tmp_path / "s", frames=4, length_m=3.0, moving_objects=2, width=32, height=24))
    rs = mesh_scene(s)
    gt = s.pose_set("ground_truth")
    for i in range(len(s.frames("lidar_top"))):
        points, _ = lidar_world(s, gt, i)
        assert rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().max() < 5e-3


# --- determinism, config, atomicity --------------------------------------------------------------------------------
def _arrays(scene):
    out = {}
    for sensor in scene.sensors:
        for i in range(len(scene.frames(sensor))):
            out[(sensor, i)] = scene.load_points(sensor, i) if scene.sensors[sensor].kind == "lidar" else \
                scene.load_image(sensor, i)
    for name in scene.pose_sets():
        ps = scene.pose_set(name)
        out[name] = ps.trajectory.T_world_from_x
        out.update({(name, k): v for k, v in ps.extrinsics.items()})
    return out


def test_same_seed_is_byte_identical_and_another_seed_differs(tiny, tmp_path):
    again = drivepose.open_scene(generate(tmp_path / "again", seed=0, threads=1))  # the fixture used threads
    a, b = _arrays(tiny), _arrays(again)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k
    assert (tiny.path / "scene.json").read_bytes() == (again.path / "scene.json").read_bytes()
    other = drivepose.open_scene(generate(tmp_path / "other", seed=1, frames=4, length_m=2.0))
    assert not np.array_equal(other.load_image("cam_front", 0), tiny.load_image("cam_front", 0))
    assert other.metadata["synthetic"]["perturbation"] != tiny.metadata["synthetic"]["perturbation"]


def test_interrupted_generation_leaves_no_scene(tmp_path, monkeypatch):
    calls = {"n": 0}
    original = render.Renderer.render_camera

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(render.Renderer, "render_camera", failing)
    out = tmp_path / "parent" / "scene"
    with pytest.raises(KeyboardInterrupt):
        generate(out, frames=6, length_m=4.0)
    assert not out.exists() and list(out.parent.iterdir()) == []


def test_config_errors_and_existing_output(tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'tiny'"):
        resolve(Config(preset="tiyn"))
    with pytest.raises(ConfigError, match="faster than 25 m/s"):
        resolve(Config(preset="tiny", frames=3, length_m=100.0))
    out = tmp_path / "exists"
    out.mkdir()
    with pytest.raises(DriveposeError, match="already exists"):
        SyntheticAdapter(Config(preset="tiny")).convert(None, None, out, NullProgress())
    adapter = SyntheticAdapter(Config(preset="tiny", seed=3))
    assert adapter.scenes(None) == ["synthetic-tiny-seed3"]
    with pytest.raises(DriveposeError, match="one scene"):
        adapter.convert(None, "other", tmp_path / "x", NullProgress())
    c = resolve(Config(preset="tiny", width=40))
    assert c.width == 40 and c.height == PRESETS["tiny"]["height"]


def test_conformance_kit(tmp_path):
    from drivepose.testing import check_adapter, check_registered

    assert check_registered("adapter", "synthetic", SyntheticAdapter) is SyntheticAdapter
    scene = check_adapter(SyntheticAdapter, tmp_path / "s",
                          overrides=["preset=tiny", "frames=3", "length_m=1.0", "width=16", "height=12"])
    assert scene.sensors["cam_front"].width == 16
