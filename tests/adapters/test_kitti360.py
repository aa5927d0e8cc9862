"""KITTI-360 adapter on a format-faithful fixture: poses, intrinsics, points, masks, options, export, bad inputs."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from drivepose import open_scene
from drivepose.dynamic import camera_mask
from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.model import Boxes, PoseSet, Trajectory
from drivepose.progress import NullProgress
from drivepose_adapters.kitti360 import Config, Kitti360Adapter

try:  # tests/adapters is a plain folder or (if someone adds __init__.py) a package
    from . import fixtures_kitti360 as fx
except ImportError:
    import fixtures_kitti360 as fx

SENSORS = ("image_00", "image_01", "velodyne")


def convert(root: Path, out: Path, **options) -> Path:
    options.setdefault("subsequence_first_frame", 0)
    options.setdefault("subsequence_length_m", 1.0)
    return Kitti360Adapter(Config(**options)).convert(root, fx.SEQ, out, NullProgress())


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    base = tmp_path_factory.mktemp("kitti360")
    truth = fx.make_kitti360(base / "KITTI-360")
    scene = open_scene(convert(truth.root, base / "scene"))
    return truth, scene


def frame_ids(scene) -> list[int]:
    with np.load(scene.path / "kitti360" / "frames.npz") as z:
        return [int(f) for f in z["frame_ids"]]


def test_frames_are_the_posed_ones_with_the_velodyne_clock(fixture):
    truth, scene = fixture
    assert frame_ids(scene) == list(fx.POSED)  # 0, 1 and the gap at 5 have files but no pose
    expected = np.array([truth.velodyne_ns[f] for f in fx.POSED])
    for sensor in SENSORS:
        np.testing.assert_array_equal(scene.frames(sensor).timestamps_ns, expected)
    assert scene.reference_sensor == "velodyne"
    assert scene.metadata["kitti360"]["frames"]["unposed_skipped"] == 1
    assert scene.metadata["time_synchronised"] is True  # triggered cameras: `pose.time_offsets` auto leaves time out
    with np.load(scene.path / "kitti360" / "frames.npz") as z:  # each sensor's own recorded times are kept
        np.testing.assert_array_equal(z["image_00.native_timestamps_ns"],
                                      [truth.camera_ns["image_00"][f] for f in fx.POSED])


def test_poses_and_rig_match_the_known_values(fixture):
    truth, scene = fixture
    ps = scene.pose_set("original")
    for sensor in SENSORS:  # the R_rect chain: rectified camera = camToPose @ inv(R_rect)
        np.testing.assert_allclose(ps.T_rig_from_sensor(sensor), truth.T_rig_from_sensor(sensor), atol=1e-12)
    t = scene.frames("velodyne").timestamps_ns
    for sensor in SENSORS:
        T = ps.T_world_from_sensor(sensor, t)
        for k, f in enumerate(fx.POSED):
            np.testing.assert_allclose(T[k], truth.T_world_from_sensor(sensor, f), atol=1e-9)
    # and image_00 reproduces the dataset's own cam0_to_world.txt
    check = scene.metadata["kitti360"]["cam0_to_world_check"]
    assert check["frames"] == len(fx.POSED) and check["max_translation_m"] < 1e-9


def test_intrinsics_from_p_rect_and_s_rect(fixture):
    truth, scene = fixture
    for cam in ("image_00", "image_01"):
        s = scene.sensors[cam]
        assert (s.width, s.height, s.camera_model) == (fx.W, fx.H, "pinhole")
        np.testing.assert_array_equal(s.K, truth.K[cam])
        np.testing.assert_array_equal(scene.load_image(cam, 0), truth.images[(cam, fx.POSED[0])])
    calib = scene.metadata["kitti360"]["calibration"]
    assert calib["P_rect"]["image_01"][0][3] == pytest.approx(-fx.FX * fx.BASELINE)
    mei = calib["fisheye_mei"]  # %YAML:1.0 files, one with a `key:value` without a space
    assert mei["image_02"]["image_width"] == fx.FISHEYE_SIZE and mei["image_03"]["xi"] == pytest.approx(fx.MEI["xi"])
    assert mei["image_02"]["gamma1"] == pytest.approx(fx.MEI["gamma1"])


def test_lidar_points_in_world_without_the_moving_car(fixture):
    truth, scene = fixture
    ps = scene.pose_set("original")
    assert scene.sensors["velodyne"].point_columns == ("x", "y", "z", "reflectance")
    for k, f in enumerate(fx.POSED):
        pts = scene.load_points("velodyne", k)
        T = ps.T_world_from_sensor("velodyne", scene.frames("velodyne")[k].timestamp_ns)[0]
        world = se3.transform_points(T, pts[:, :3].astype(np.float64))
        np.testing.assert_allclose(world, truth.static_points_world[f], atol=1e-4)
        kept = truth.scans[f][np.isin(truth.scans[f][:, 3], pts[:, 3])]
        np.testing.assert_array_equal(pts, kept)  # reflectance kept, order kept, the car's 6 points gone
    assert scene.metadata["kitti360"]["conversion"]["velodyne"]["dynamic_points_removed"] == 6 * len(fx.POSED)


def test_boxes_and_dynamic_masks(fixture):
    truth, scene = fixture
    boxes = scene.boxes()
    moving = boxes.select(boxes.moving)
    assert set(moving.category) == {"car"} and len(np.unique(moving.instance_ids)) == 1
    assert moving.instance_ids[0] == 26 * 1000 + fx.CAR_INSTANCE  # the devkit's globalId (car id 26)
    # one box per frame 2..8, the unposed frame 5 included (timed with its Velodyne timestamp)
    np.testing.assert_array_equal(np.sort(moving.timestamps_ns), [truth.velodyne_ns[f] for f in range(2, 9)])
    i5 = int(np.flatnonzero(moving.timestamps_ns == truth.velodyne_ns[5])[0])
    np.testing.assert_allclose(moving.T_world_from_box[i5], truth.car_boxes[5], atol=1e-9)
    np.testing.assert_allclose(moving.size_lwh[i5], fx.CAR_SIZE, atol=1e-9)
    static = boxes.select(~boxes.moving)
    assert {"building", "car"} == set(static.category)
    margin = Config().dynamic_mask_margin_m
    for cam in ("image_00", "image_01"):
        for k, f in enumerate(fx.POSED):
            live = Boxes(np.array([0]), np.array([1]), truth.car_boxes[f][None], fx.CAR_SIZE[None],
                         np.array([True]), np.array(["car"]))
            expected = camera_mask(scene.sensors[cam].camera, truth.T_world_from_sensor(cam, f), live, margin)
            mask = scene.load_mask(cam, k)
            np.testing.assert_array_equal(mask, expected)
            assert 0 < mask.sum() < mask.size
            assert mask[4, 7]  # the car is straight ahead


def test_images_are_linked_by_default_and_copied_on_request(fixture, tmp_path):
    truth, scene = fixture
    linked = scene.frames("image_00")[0].path
    assert linked.is_symlink() and linked.resolve() == truth.image_path("image_00", fx.POSED[0]).resolve()
    copied = open_scene(convert(truth.root, tmp_path / "copy", copy_images=True, masks=False))
    path = copied.frames("image_01")[1].path
    assert not path.is_symlink()
    assert path.read_bytes() == truth.image_path("image_01", fx.POSED[1]).read_bytes()
    assert copied.frames("image_01")[0].mask_path is None


def test_downscale_scales_k_and_box_filters_images(fixture, tmp_path):
    truth, _ = fixture
    scene = open_scene(convert(truth.root, tmp_path / "half", downscale=2))
    s = scene.sensors["image_00"]
    assert (s.width, s.height) == (fx.W // 2, fx.H // 2)
    np.testing.assert_allclose(s.K, [[fx.FX / 2, 0, 3.5], [0, fx.FX / 2, 1.5], [0, 0, 1]])
    full = truth.images[("image_00", fx.POSED[0])].astype(np.float64)
    expected = np.round(full.reshape(4, 2, 8, 2, 3).mean(axis=(1, 3))).astype(np.uint8)
    np.testing.assert_array_equal(scene.load_image("image_00", 0), expected)
    assert scene.load_mask("image_00", 0).shape == (4, 8)


def test_frames_and_cameras_options(fixture, tmp_path):
    truth, _ = fixture
    scene = open_scene(convert(truth.root, tmp_path / "a", frames="3:7", cameras="image_01"))
    assert frame_ids(scene) == [3, 4, 6] and set(scene.sensors) == {"image_01", "velodyne"}
    scene = open_scene(convert(truth.root, tmp_path / "b", frames="6:"))
    assert frame_ids(scene) == [6, 7, 8]
    with pytest.raises(DriveposeError, match="no camera 'image_09'"):
        convert(truth.root, tmp_path / "d", cameras="image_09")
    with pytest.raises(DriveposeError, match="no posed frame"):
        convert(truth.root, tmp_path / "e", frames="100:200")
    assert not any(p.name in "cde" for p in tmp_path.iterdir())


def devkit_fisheye_pixel(p_cam: np.ndarray, m: dict) -> np.ndarray:
    """kitti360Scripts `CameraFisheye.cam2image`, with the tangential p1, p2 terms it leaves out added back."""
    x, y, z = p_cam / np.linalg.norm(p_cam)
    x, y = x / (z + m["xi"]), y / (z + m["xi"])
    r2 = x * x + y * y
    radial = 1 + m["k1"] * r2 + m["k2"] * r2 * r2
    xd = x * radial + 2 * m["p1"] * x * y + m["p2"] * (r2 + 2 * x * x)
    yd = y * radial + m["p1"] * (r2 + 2 * y * y) + 2 * m["p2"] * x * y
    return np.array([m["gamma1"] * xd + m["u0"], m["gamma2"] * yd + m["v0"]])


def test_fisheyes_convert_with_cameras_all(fixture, tmp_path):
    truth, _ = fixture
    scene = open_scene(convert(truth.root, tmp_path / "all", cameras="all"))
    assert set(scene.sensors) == {"image_00", "image_01", "image_02", "image_03", "velodyne"}
    cam = scene.sensors["image_02"].camera
    assert (cam.model, cam.width, cam.height) == ("mei", fx.FISHEYE_SIZE, fx.FISHEYE_SIZE)
    assert cam.distortion == pytest.approx({k: fx.MEI[k] for k in ("xi", "k1", "k2", "p1", "p2")})
    np.testing.assert_array_equal(scene.load_image("image_03", 1), truth.images[("image_03", fx.POSED[1])])
    original = scene.pose_set("original")
    for name in ("image_02", "image_03"):  # camk_to_world = pose @ camToPose[k], no rectification
        np.testing.assert_allclose(original.extrinsics[name], truth.cam_to_pose[name], atol=1e-9)
    # a world point beside the car, through the stored camera and through the devkit's formula
    f = fx.POSED[2]
    T_world_from_camera = truth.T_world_from_rig[f] @ truth.cam_to_pose["image_02"]
    p_cam = np.array([1.5, -0.4, 0.8])  # 62° off the optical axis
    X = se3.transform_points(T_world_from_camera, p_cam[None])
    T_scene = original.T_world_from_sensor("image_02", scene.frames("image_02").timestamps_ns[2:3])[0]
    uv, ok = cam.project(se3.transform_points(se3.inverse(T_scene), X))
    assert ok[0] and cam.in_image(uv)[0]
    np.testing.assert_allclose(uv[0], devkit_fisheye_pixel(p_cam, fx.MEI), atol=1e-6)


def test_subsequence_preset_from_a_configurable_first_frame(fixture, tmp_path):
    truth, scene = fixture
    assert scene.subsequences()[0].first_index == 0
    default = open_scene(convert(truth.root, tmp_path / "paper", subsequence_first_frame=500,
                                 subsequence_length_m=None))
    assert default.subsequences() == []  # the paper's frame 500 is beyond this short drive
    later = open_scene(convert(truth.root, tmp_path / "later", subsequence_first_frame=4))
    subs = later.subsequences()
    assert subs[0].first_index == 2 and subs[0].start_ns == truth.velodyne_ns[4]
    assert all(s.length_m >= 1.0 for s in subs)


def test_rounded_files_like_the_real_ones_are_orthonormalised(tmp_path):
    truth = fx.make_kitti360(tmp_path / "KITTI-360", precision="kitti")
    scene = open_scene(convert(truth.root, tmp_path / "scene"))
    ps = scene.pose_set("original")
    assert se3.is_rigid(ps.trajectory.T_world_from_x, atol=1e-12).all()
    T = ps.T_world_from_sensor("image_01", scene.frames("image_01").timestamps_ns)
    for k, f in enumerate(fx.POSED):
        np.testing.assert_allclose(T[k], truth.T_world_from_sensor("image_01", f), atol=2e-4)


def _perturbed(ps: PoseSet, name: str, seed: int = 3) -> PoseSet:
    rng = np.random.default_rng(seed)
    ext = {s: T @ se3.random_perturbation(rng, 0.7, 0.05) for s, T in ps.extrinsics.items()}
    traj = ps.trajectory
    T = np.stack([P @ se3.random_perturbation(rng, 0.2, 0.03) for P in traj.T_world_from_x])
    return PoseSet(name, ps.reference_sensor, ext, Trajectory(traj.timestamps_ns.copy(), T), metadata={})


def test_export_round_trip_gives_back_the_pose_set(fixture, tmp_path):
    from drivepose.export import export_scene

    truth, master = fixture
    work = tmp_path / "scene"
    shutil.copytree(master.path, work, symlinks=True)
    scene = open_scene(work)
    refined = _perturbed(scene.pose_set("original"), "refined")
    scene.write_pose_set(refined)
    root2 = tmp_path / "KITTI-360-refined"
    shutil.copytree(truth.root, root2)
    summary = export_scene(scene, "refined", "kitti360", root2, NullProgress(), overwrite=True)
    assert summary["files"] == 5  # the four pose and calibration files and the README
    poses_txt = root2 / "data_poses" / fx.SEQ / "poses.txt"
    assert [int(line.split()[0]) for line in poses_txt.read_text().splitlines()] == list(fx.POSED)
    again = open_scene(convert(root2, tmp_path / "again")).pose_set("original")
    for s in SENSORS:
        np.testing.assert_allclose(again.T_rig_from_sensor(s), refined.T_rig_from_sensor(s), atol=1e-9)
    np.testing.assert_array_equal(again.trajectory.timestamps_ns, refined.trajectory.timestamps_ns)
    np.testing.assert_allclose(again.trajectory.T_world_from_x, refined.trajectory.T_world_from_x, atol=1e-9)
    # the fisheye lines are the dataset's, and cam0_to_world.txt follows the refined image_00
    calib_text = (root2 / "calibration" / "calib_cam_to_pose.txt").read_text()
    lines = dict(line.split(":", 1) for line in calib_text.split("\n") if line)
    np.testing.assert_allclose(np.array(lines["image_02"].split(), float), truth.cam_to_pose["image_02"][:3].ravel())
    cam0 = np.loadtxt(root2 / "data_poses" / fx.SEQ / "cam0_to_world.txt")
    np.testing.assert_allclose(cam0[:, 1:].reshape(-1, 4, 4),
                               refined.T_world_from_sensor("image_00", refined.trajectory.timestamps_ns), atol=1e-9)


def test_velodyne_is_a_raw_clockwise_10_hz_sweep_and_the_cameras_global_shutter(fixture):
    _, scene = fixture
    velodyne = scene.sensors["velodyne"]
    assert not velodyne.motion_compensated
    assert (velodyne.spin_period_ns, velodyne.spin_start_azimuth_rad, velodyne.spin_direction) == (
        100_000_000, pytest.approx(np.pi), -1)
    assert all(scene.sensors[c].readout_ns == 0 for c in ("image_00", "image_01"))
    assert scene.pose_set("original").time_offsets_ns == {}
    # the devkit's unwrapping (curlVelodyneData): a point at azimuth a is measured a / 2 pi of a sweep before the
    # frame's time (facing forward); behind is the start and the end of the sweep
    from drivepose.temporal import point_time_offsets_s

    a = np.array([0.0, np.pi / 2, -np.pi / 2, np.pi - 1e-6])
    pts = np.stack([np.cos(a), np.sin(a), np.zeros(4), np.zeros(4)], axis=1)
    np.testing.assert_allclose(point_time_offsets_s(velodyne, pts), -a / (2 * np.pi) * 0.1, atol=1e-9)


def test_a_scene_converted_before_the_timing_fields_opens_as_it_did(fixture, tmp_path):
    """scene.json without the fields: a compensated Velodyne (the defaults), and the same poses."""
    import json

    _, master = fixture
    work = tmp_path / "old"
    shutil.copytree(master.path, work, symlinks=True)
    meta = json.loads((work / "scene.json").read_text())
    for key in ("motion_compensated", "spin_period_ns", "spin_start_azimuth_rad", "spin_direction"):
        del meta["sensors"]["velodyne"][key]
    (work / "scene.json").write_text(json.dumps(meta))
    old = open_scene(work)
    assert old.sensors["velodyne"].motion_compensated and old.sensors["velodyne"].spin_period_ns == 0
    t = old.frames("velodyne").timestamps_ns
    np.testing.assert_array_equal(old.pose_set("original").T_world_from_sensor("image_00", t),
                                  master.pose_set("original").T_world_from_sensor("image_00", t))


def test_export_bakes_the_time_offsets_into_the_per_frame_poses(fixture, tmp_path):
    """poses.txt: the rig at the Velodyne's capture time; cam0_to_world.txt: image_00 at its own; image_01's offset
    has no place (README, log)."""
    from drivepose.export import export_scene

    truth, master = fixture
    work = tmp_path / "scene"
    shutil.copytree(master.path, work, symlinks=True)
    scene = open_scene(work)
    ps = scene.pose_set("original").copy("late")
    ps.time_offsets_ns.update(velodyne=2_000_000, image_00=9_000_000, image_01=-3_000_000)
    scene.write_pose_set(ps)
    messages = []
    progress = NullProgress()
    progress.log = messages.append
    export_scene(scene, "late", "kitti360", tmp_path / "out", progress)
    t = scene.frames("velodyne").timestamps_ns
    poses = np.loadtxt(tmp_path / "out" / "data_poses" / fx.SEQ / "poses.txt")
    rig = ps.T_world_from_sensor("velodyne", t) @ se3.inverse(ps.T_rig_from_sensor("velodyne"))
    np.testing.assert_allclose(poses[:, 1:].reshape(-1, 3, 4), rig[:, :3], atol=1e-9)
    assert np.abs(rig - ps.T_world_from_rig(t)).max() > 1e-3  # 2 ms moved the poses
    cam0 = np.loadtxt(tmp_path / "out" / "data_poses" / fx.SEQ / "cam0_to_world.txt")
    np.testing.assert_allclose(cam0[:, 1:].reshape(-1, 4, 4), ps.T_world_from_sensor("image_00", t), atol=1e-9)
    assert "image_01 -3 ms" in (tmp_path / "out" / "README.md").read_text()
    assert any("image_01 -3 ms" in m for m in messages)


def test_export_of_the_original_reproduces_the_dataset_files(fixture, tmp_path):
    from drivepose.export import export_scene

    truth, scene = fixture
    export_scene(scene, "original", "kitti360", tmp_path / "out", NullProgress())
    for rel in (f"data_poses/{fx.SEQ}/poses.txt", f"data_poses/{fx.SEQ}/cam0_to_world.txt",
                "calibration/calib_cam_to_velo.txt"):
        np.testing.assert_allclose(np.loadtxt(tmp_path / "out" / rel), np.loadtxt(truth.root / rel), atol=1e-9)


# --- bad inputs: one clear error naming the file, nothing at --out -----------------------------------------------

def _truncate(path: Path, keep: int | None = None) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: (len(data) // 2 if keep is None else keep)])


BAD_INPUTS = {
    "wrong_root": (lambda t: None, "not a KITTI-360 root", lambda t: t.root / "data_poses"),
    "missing_calibration": (lambda t: (t.root / "calibration" / "calib_cam_to_velo.txt").unlink(),
                            "calibration file is missing", lambda t: t.root / "calibration" / "calib_cam_to_velo.txt"),
    "missing_image": (lambda t: t.image_path("image_01", 4).unlink(), "1 of 6 image_01 images of posed frames are "
                      "missing", lambda t: t.image_path("image_01", 4)),
    "truncated_scan": (lambda t: _truncate(t.scan_path(6), 4 * 4 * 7 + 3), "truncated: 115 bytes",
                       lambda t: t.scan_path(6)),
    "corrupt_png": (lambda t: _truncate(t.image_path("image_00", 7)), "corrupt image_00 image",
                    lambda t: t.image_path("image_00", 7)),
    "bad_timestamp": (lambda t: t.path("data_3d_raw", fx.SEQ, "velodyne_points", "timestamps.txt").write_text(
        "".join(fx.format_timestamp(t.velodyne_ns[f]) + "\n" for f in range(7))),
        "no line for frame 7", lambda t: t.path("data_3d_raw", fx.SEQ, "velodyne_points", "timestamps.txt")),
    "bad_pose_line": (lambda t: (t.root / "data_poses" / fx.SEQ / "poses.txt").write_text("2 1 0 0\n"),
                      "expected 13 numbers", lambda t: t.root / "data_poses" / fx.SEQ / "poses.txt"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_gives_one_clear_error_and_writes_nothing(fixture, tmp_path, case):
    truth, _ = fixture
    root = tmp_path / "KITTI-360"
    shutil.copytree(truth.root, root)
    t = fx.Kitti360Truth(root, fx.SEQ, truth.posed, truth.velodyne_ns, truth.camera_ns, {}, {}, {}, {}, {}, np.eye(4))
    damage, message, named = BAD_INPUTS[case]
    damage(t)
    source = root / "data_poses" if case == "wrong_root" else root
    out = tmp_path / "out" / "scene"
    with pytest.raises(DriveposeError) as err:
        Kitti360Adapter(Config()).convert(source, fx.SEQ, out, NullProgress())
    assert message in str(err.value)
    assert str(named(t)) in str(err.value)
    assert not out.exists()
    assert not (out.parent.exists() and os.listdir(out.parent))  # no partial folder either


def test_cli_convert_and_one_line_errors(fixture, tmp_path, capsys):
    from drivepose.cli.main import main

    truth, _ = fixture
    out = tmp_path / "cli"
    assert main(["convert", "kitti360", str(truth.root), "--scene", "0000", "--out", str(out), "--frames", "3:7",
                 "--cameras", "image_00", "--dynamic-mask-margin-m", "0.2", "--copy-images"]) == 0
    scene = open_scene(out)
    assert frame_ids(scene) == [3, 4, 6] and scene.meta["source"]["config"]["dynamic_mask_margin_m"] == 0.2
    capsys.readouterr()
    assert main(["convert", "kitti360", str(tmp_path), "--scene", "0000", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "not a KITTI-360 root" in err[0]


def test_conformance_kit(fixture, tmp_path):
    from drivepose.testing import check_adapter

    truth, _ = fixture
    scene = check_adapter(Kitti360Adapter, tmp_path / "kit", source=truth.root,
                          overrides=["subsequence_first_frame=0"])
    assert scene.name == fx.SEQ
    assert Kitti360Adapter(Config()).scenes(truth.root) == [fx.SEQ]
