"""Time ground truth of the synthetic scenes (`Config.timing`): camera time offsets, rolling shutters and LiDAR
sweeps that are not motion-compensated, each checked against the pose model of `drivepose.temporal`."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import drivepose
from drivepose import temporal
from drivepose.config import build_config
from drivepose.dynamic import boxes_at, camera_mask
from drivepose.errors import ConfigError
from drivepose.geometry import se3
from drivepose.progress import NullProgress

o3d = pytest.importorskip("open3d")
pytest.importorskip("trimesh")

from drivepose_adapters.synthetic import PRESETS, Config, SyntheticAdapter, build, render, timing, traffic  # noqa: E402
from drivepose_adapters.synthetic import adapter as adapter_module  # noqa: E402
from drivepose_adapters.synthetic.config import Timing, resolve  # noqa: E402

# 3 m in 0.3 s (10 m/s) past one moving car: every time effect moves the image by pixels and the points by cm
DRIVE = dict(preset="tiny", frames=4, length_m=3.0, moving_objects=1)
OFFSET_BOUND_MS = 30.0
READOUT_MS = 60.0


def convert(out, **fields):
    SyntheticAdapter(Config(**{**DRIVE, **fields})).convert(None, None, out, NullProgress())
    return drivepose.open_scene(out)


@pytest.fixture(scope="module")
def reference():
    """The drive with every switch off, unrendered, and its renderer (the same street, rig and traffic)."""
    model = build(resolve(Config(**DRIVE)))
    return model, adapter_module._renderer(model)


@pytest.fixture(scope="module")
def offsets_and_spin(tmp_path_factory):
    """Camera time offsets and un-deskewed sweeps whose point times follow from the azimuth."""
    return convert(tmp_path_factory.mktemp("time") / "offsets",
                   timing=Timing(camera_time_offset_ms=OFFSET_BOUND_MS, lidar_spin=True))


@pytest.fixture(scope="module")
def shutter_and_column(tmp_path_factory):
    """A rolling shutter (images without supersampling: each pixel its own ray) and un-deskewed sweeps with a
    `time_offset_s` column."""
    return convert(tmp_path_factory.mktemp("time") / "shutter", supersample=1,
                   timing=Timing(rolling_shutter_ms=READOUT_MS, lidar_spin=True, lidar_point_times="time_offset_s"))


@pytest.fixture(scope="module")
def column_shutter(tmp_path_factory):
    """A rolling shutter that reads columns left to right (Waymo's), compensated sweeps."""
    return convert(tmp_path_factory.mktemp("time") / "columns", supersample=1,
                   timing=Timing(rolling_shutter_ms=READOUT_MS, rolling_shutter_direction="left_to_right"))


def mesh_distance(scene, points_world):
    mesh = o3d.t.io.read_triangle_mesh(str(scene.path / scene.metadata["synthetic"]["mesh"]["path"]))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(mesh)
    return rs.compute_distance(o3d.core.Tensor(points_world.astype(np.float32))).numpy()


def without_offsets(pose_set):
    T = pose_set.copy()
    T.time_offsets_ns = {}
    return T


# --- config and metadata -----------------------------------------------------------------------------------------
def test_presets_have_their_datasets_time_effects_and_switches_are_settable():
    for name in PRESETS:
        t = resolve(Config(preset=name)).timing
        dataset = name.removesuffix("-tiny")
        assert t.camera_time_offset_ms == 0.0  # an unknown offset is never a dataset's documented property
        assert t.lidar_spin == (dataset == "kitti360")  # raw Velodyne sweeps
        assert (t.rolling_shutter_ms, t.rolling_shutter_direction) == (
            (50.0, "left_to_right") if dataset == "waymo" else (0.0, "top_to_bottom"))
        assert t.enabled == (dataset in ("kitti360", "waymo"))
        assert t.lidar_point_times == ("time_offset_s" if name.startswith("pandaset") else "azimuth")
    c = resolve(build_config(Config, overrides=["preset=waymo-tiny", "timing.rolling_shutter_ms=30",
                                                "timing.rolling_shutter_direction=bottom_to_top",
                                                "timing.camera_time_offset_ms=5", "timing.lidar_spin=true",
                                                "timing.lidar_point_times=time_offset_s"]))
    assert c.timing == Timing(camera_time_offset_ms=5.0, rolling_shutter_ms=30.0,
                              rolling_shutter_direction="bottom_to_top", lidar_spin=True,
                              lidar_point_times="time_offset_s") and c.timing.enabled
    with pytest.raises(ConfigError, match="timing.rolling_shutter_direction"):
        resolve(Config(preset="tiny", timing=Timing(rolling_shutter_direction="diagonal")))
    with pytest.raises(ConfigError, match="timing.rolling_shutter_ms"):
        resolve(Config(preset="tiny", timing=Timing(rolling_shutter_ms=-1.0)))
    with pytest.raises(ConfigError, match="timing.camera_time_offset_ms"):
        resolve(Config(preset="tiny", timing=Timing(camera_time_offset_ms=1000.0)))
    with pytest.raises(ConfigError, match="timing.lidar_point_times"):
        resolve(Config(preset="tiny", timing=Timing(lidar_point_times="ring")))


def test_a_scene_promises_synchronisation_where_its_datasets_adapter_does():
    """Generic presets and the KITTI-360-shaped ones (triggered cameras) promise it, unless cameras get time
    offsets; the other dataset-shaped presets promise nothing, as their adapters do not."""
    for name in PRESETS:
        dataset = name.removesuffix("-tiny")
        expected = dataset not in ("nuscenes", "pandaset", "waymo")
        assert adapter_module.promises_synchronisation(resolve(Config(preset=name))) == expected, name
        offsets = resolve(Config(preset=name, timing=Timing(camera_time_offset_ms=5.0)))
        assert not adapter_module.promises_synchronisation(offsets), name


def test_metadata_records_the_time_model(reference, offsets_and_spin, shutter_and_column):
    model, _ = reference
    off = adapter_module._metadata(model, None)
    assert "timing" not in off and "timing" not in off["config"]  # scenes without time effects are unchanged
    meta = offsets_and_spin.metadata["synthetic"]
    assert meta["timing"]["time_offsets_ns"] == offsets_and_spin.pose_set("ground_truth").time_offsets_ns
    assert meta["timing"]["rolling_shutter"] is None
    assert meta["timing"]["lidar_spin"] == {"sensor": "lidar_top", "spin_period_ns": 100_000_000,
                                            "spin_start_azimuth_rad": np.pi, "spin_direction": -1,
                                            "point_times": "azimuth"}
    assert meta["config"]["timing"]["camera_time_offset_ms"] == OFFSET_BOUND_MS
    shutter = shutter_and_column.metadata["synthetic"]["timing"]
    assert shutter["rolling_shutter"] == {"readout_ns": int(READOUT_MS * 1e6), "readout_direction": "top_to_bottom"}
    assert shutter["time_offsets_ns"] == {} and shutter["lidar_spin"]["point_times"] == "time_offset_s"


# --- camera time offsets -----------------------------------------------------------------------------------------
def test_offsets_are_in_ground_truth_only_bounded_and_seeded(reference, offsets_and_spin):
    model, _ = reference
    scene = offsets_and_spin
    gt, original = scene.pose_set("ground_truth"), scene.pose_set("original")
    offsets = gt.time_offsets_ns
    assert sorted(offsets) == sorted(scene.cameras()) and original.time_offsets_ns == {}
    assert all(0 < abs(dt) <= OFFSET_BOUND_MS * 1e6 for dt in offsets.values())
    assert len(set(offsets.values())) == len(offsets)
    draw = [timing.camera_time_offsets_ns(adapter_module._rng(seed, "camera_time_offsets"), scene.cameras(),
                                          OFFSET_BOUND_MS) for seed in (0, 0, 1)]
    assert draw[0] == draw[1] == offsets and draw[2] != offsets
    # an independent stream: the rest of the scene is the one without offsets
    for name, pose_set in (("ground_truth", gt), ("original", original)):
        ref = getattr(model, name)
        np.testing.assert_array_equal(pose_set.trajectory.T_world_from_x, ref.trajectory.T_world_from_x)
        for sensor, T in ref.extrinsics.items():
            np.testing.assert_array_equal(pose_set.extrinsics[sensor], T)
    for cam in scene.cameras():
        np.testing.assert_array_equal(scene.frames(cam).timestamps_ns, model.camera_ns[cam])


def test_an_image_stamped_t_shows_the_world_at_t_plus_its_offset(reference, offsets_and_spin):
    model, renderer = reference
    scene = offsets_and_spin
    gt = scene.pose_set("ground_truth")
    plain = without_offsets(gt)
    masks_moved = 0
    for cam in scene.cameras():
        sensor, dt = scene.sensors[cam], gt.time_offset_ns(cam)
        rays = render.CameraRays.of(sensor.camera, model.config.supersample)
        for i, t in enumerate(scene.frames(cam).timestamps_ns):
            t = int(t)
            T_then = plain.T_world_from_sensor(cam, t + dt, outside="extrapolate")[0]
            np.testing.assert_allclose(gt.T_world_from_sensor(cam, t)[0], T_then, atol=1e-9)
            shown = scene.load_image(cam, i).astype(int)
            then = renderer.render_camera(rays, T_then, traffic.scene_at(model.moving, model.lidar_ns, t + dt))
            stamped = renderer.render_camera(rays, plain.T_world_from_sensor(cam, t)[0],
                                             traffic.scene_at(model.moving, model.lidar_ns, t))
            assert np.abs(shown - then).mean() < 0.05 and np.abs(shown - stamped).mean() > 0.5
            mask = scene.load_mask(cam, i)
            margin = model.config.dynamic_mask_margin_m
            np.testing.assert_array_equal(mask, camera_mask(sensor.camera, T_then, boxes_at(model.boxes, t + dt),
                                                            margin))
            masks_moved += not np.array_equal(mask, camera_mask(sensor.camera, T_then, boxes_at(model.boxes, t),
                                                                margin))
    assert masks_moved > 0  # the moving car is masked where it is at t + dt


# --- rolling shutter ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scene_name, direction", [("shutter_and_column", "top_to_bottom"),
                                                   ("column_shutter", "left_to_right")])
def test_rolling_shutter_renders_each_line_at_its_own_pose(reference, request, scene_name, direction):
    model, renderer = reference
    scene = request.getfixturevalue(scene_name)
    gt = scene.pose_set("ground_truth")
    for cam in scene.cameras():
        sensor = scene.sensors[cam]
        assert sensor.readout_ns == int(READOUT_MS * 1e6) and sensor.readout_direction == direction
        rays = render.CameraRays.of(sensor.camera, 1)
        t = int(scene.frames(cam).timestamps_ns[1])
        image = scene.load_image(cam, 1).astype(int)
        rows = direction == "top_to_bottom"
        lines = sensor.height if rows else sensor.width
        line_of = (lambda img, k: img[k]) if rows else (lambda img, k: img[:, k])
        global_shutter = {}
        for k in (0, lines // 2, lines - 1):
            within_s = float(temporal.line_time_offsets_s(sensor, 0 if rows else k, k if rows else 0))
            T_line = gt.T_world_from_sensor(cam, t, within_frame_s=within_s)[0]
            slice_ns = t + int(round(within_s / timing.MOVING_STEP_S) * timing.MOVING_STEP_S * 1e9)
            global_shutter[k] = renderer.render_camera(
                rays, T_line, traffic.scene_at(model.moving, model.lidar_ns, slice_ns), adaptive=False).astype(int)
            assert np.abs(line_of(image, k) - line_of(global_shutter[k], k)).max() <= 1
        first, last = 0, lines - 1  # and a global shutter at the other end's time shows something else
        assert max(np.abs(line_of(image, first) - line_of(global_shutter[last], first)).mean(),
                   np.abs(line_of(image, last) - line_of(global_shutter[first], last)).mean()) > 2.0


# --- LiDAR sweeps that are not motion-compensated ----------------------------------------------------------------
@pytest.mark.parametrize("scene_name", ["offsets_and_spin", "shutter_and_column"])
def test_deskewing_an_un_deskewed_sweep_puts_it_back_on_the_street(request, scene_name):
    scene = request.getfixturevalue(scene_name)
    lidar = scene.reference_sensor
    sensor = scene.sensors[lidar]
    assert not sensor.motion_compensated and sensor.spin_period_ns == 100_000_000
    gt = scene.pose_set("ground_truth")
    for i in (0, len(scene.frames(lidar)) - 1):  # the first sweep starts before the trajectory
        t = int(scene.frames(lidar).timestamps_ns[i])
        points = scene.load_points(lidar, i)
        times = temporal.point_time_offsets_s(sensor, points)
        assert times.min() > -0.0501 and times.max() < 0.0501 and np.ptp(times) > 0.099
        T = gt.T_world_from_sensor(lidar, t)[0]
        deskewed = mesh_distance(scene, se3.transform_points(
            T, temporal.deskew(points, times, gt, lidar, t)[:, :3].astype(np.float64)))
        smeared = mesh_distance(scene, se3.transform_points(T, points[:, :3].astype(np.float64)))
        assert np.percentile(deskewed, 99) < 2e-3 and deskewed.max() < 5e-3
        assert np.percentile(smeared, 90) > 0.03


def test_time_column_records_the_azimuth_time(shutter_and_column):
    scene = shutter_and_column
    sensor = scene.sensors[scene.reference_sensor]
    assert sensor.point_columns == ("x", "y", "z", "intensity", "time_offset_s")
    points = scene.load_points(scene.reference_sensor, 1)
    by_azimuth = dataclasses.replace(sensor, point_columns=sensor.point_columns[:4])
    np.testing.assert_allclose(temporal.point_time_offsets_s(sensor, points),
                               temporal.point_time_offsets_s(by_azimuth, points[:, :4]), atol=1e-7)
