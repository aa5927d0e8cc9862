"""Scene format v1: round trips, one clear SceneFormatError per kind of bad input, atomic writes, pose sets."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scene_helpers import camera_sensor, image, lidar_sensor, make_scene, perturbed, rig_trajectory

from drivepose import open_scene
from drivepose.errors import DriveposeError, SceneFormatError
from drivepose.format import SceneWriter
from drivepose.format.v1 import FORMAT_VERSION
from drivepose.geometry import se3
from drivepose.model import Boxes, PoseSet, Subsequence, Trajectory


@pytest.fixture(scope="module")
def master(tmp_path_factory) -> Path:
    boxes = Boxes(np.array([10, 20]), np.array([1, 1]), np.stack([np.eye(4)] * 2), np.ones((2, 3)),
                  np.array([True, True]), np.array(["car", "car"]))
    subs = [Subsequence("000", 0, 10, 5.0, 0, 2)]
    return make_scene(tmp_path_factory.mktemp("fmt") / "tiny", n_frames=4, cameras=2, masks=True, boxes=boxes,
                      subsequences=subs)


@pytest.fixture
def scene_dir(master, tmp_path) -> Path:
    import shutil

    dst = tmp_path / "tiny"
    shutil.copytree(master, dst)
    return dst


def open_fails(path, match: str, where: str | Path, field: str | None = None) -> SceneFormatError:
    with pytest.raises(SceneFormatError, match=match) as e:
        open_scene(path)
    assert str(where) in e.value.where, (e.value.where, where)
    if field:
        assert field in e.value.where
    return e.value


# --- round trip ------------------------------------------------------------------------------------------------

def test_round_trip(master):
    s = open_scene(master)
    assert s.cameras() == ["cam_0", "cam_1"] and s.lidars() == ["lidar"] and s.reference_sensor == "lidar"
    assert len(s.frames("cam_0")) == 4 and s.frames("cam_0").timestamps_ns.dtype == np.int64
    np.testing.assert_array_equal(s.load_image("cam_1", 2), image(32, 24, 2))
    assert s.load_points("lidar", 0).shape == (50, 4) and s.load_points("lidar", 0).dtype == np.float32
    mask = s.load_mask("cam_0", 1)
    assert mask.dtype == bool and mask[:6, :8].all() and mask.sum() == 48
    assert [x.id for x in s.subsequences()] == ["000"] and s.subsequence("000").length_m == 5.0
    assert len(s.boxes()) == 2 and s.boxes().category.tolist() == ["car", "car"]
    assert s.sensors["cam_0"].K.shape == (3, 3)
    with pytest.raises(DriveposeError, match="no sensor 'radar'"):
        s.frames("radar")
    with pytest.raises(DriveposeError, match="no subsequence"):
        s.subsequence("999")


# --- bad input: each gives one SceneFormatError naming the file and field ---------------------------------------

def test_missing_scene_directory(tmp_path):
    open_fails(tmp_path / "nope", "scene directory does not exist", tmp_path / "nope")


def test_missing_scene_json(scene_dir):
    (scene_dir / "scene.json").unlink()
    e = open_fails(scene_dir, "file is missing", scene_dir / "scene.json")
    assert e.fix


@pytest.mark.parametrize("text", ["{not json", "", "\xff\xfe", "[1, 2]"])
def test_corrupt_scene_json(scene_dir, text):
    (scene_dir / "scene.json").write_bytes(text.encode("latin-1"))
    open_fails(scene_dir, "corrupt JSON", scene_dir / "scene.json")


def test_not_a_drivepose_scene(scene_dir):
    meta = json.loads((scene_dir / "scene.json").read_text())
    meta["format"] = "something-else"
    (scene_dir / "scene.json").write_text(json.dumps(meta))
    open_fails(scene_dir, "not a drivepose scene", scene_dir / "scene.json", "format")


@pytest.mark.parametrize("version", [FORMAT_VERSION + 1, "1", None])
def test_unknown_format_version(scene_dir, version):
    meta = json.loads((scene_dir / "scene.json").read_text())
    meta["format_version"] = version
    (scene_dir / "scene.json").write_text(json.dumps(meta))
    e = open_fails(scene_dir, "unknown format version", scene_dir / "scene.json", "format_version")
    assert "upgrade" in e.fix


def test_invalid_sensor_description(scene_dir):
    meta = json.loads((scene_dir / "scene.json").read_text())
    del meta["sensors"]["cam_0"]["K"]
    (scene_dir / "scene.json").write_text(json.dumps(meta))
    open_fails(scene_dir, "invalid sensor description", scene_dir / "scene.json", "sensors")


def test_missing_last_frame_file(scene_dir):
    (scene_dir / "sensors/cam_1/data/000003.png").unlink()
    open_fails(scene_dir, "frame file is missing", scene_dir / "sensors/cam_1/data/000003.png")


def test_missing_middle_frame_file(scene_dir):
    (scene_dir / "sensors/lidar/data/000001.npy").unlink()
    open_fails(scene_dir, r"frame file is missing \(1 of 4", scene_dir / "sensors/lidar/data/000001.npy")


def test_missing_mask_file(scene_dir):
    (scene_dir / "sensors/cam_0/masks/000002.png").unlink()
    open_fails(scene_dir, "mask file is missing", scene_dir / "sensors/cam_0/masks/000002.png")


def test_frame_deleted_after_open(scene_dir):
    s = open_scene(scene_dir)
    path = scene_dir / "sensors/cam_0/data/000002.png"
    path.unlink()
    with pytest.raises(SceneFormatError, match="image is missing") as e:
        s.load_image("cam_0", 2)
    assert str(path) in e.value.where


@pytest.mark.parametrize("how", ["garbage", "truncated", "empty", "flipped"])
def test_corrupt_image(scene_dir, how):
    path = scene_dir / "sensors/cam_0/data/000001.png"
    data = path.read_bytes()
    bad = {"garbage": b"not a png at all", "truncated": data[: len(data) // 2], "empty": b"",
           "flipped": data[:60] + bytes(b ^ 0xFF for b in data[60:80]) + data[80:]}[how]
    path.write_bytes(bad)
    s = open_scene(scene_dir)  # images are read lazily
    with pytest.raises(SceneFormatError, match="corrupt image") as e:
        s.load_image("cam_0", 1)
    assert str(path) in e.value.where


def test_image_of_the_wrong_size(scene_dir):
    from PIL import Image

    path = scene_dir / "sensors/cam_0/data/000000.png"
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(path)
    with pytest.raises(SceneFormatError, match="image is 10x10, the sensor says 32x24") as e:
        open_scene(scene_dir).load_image("cam_0", 0)
    assert str(path) in e.value.where


def test_corrupt_mask(scene_dir):
    path = scene_dir / "sensors/cam_1/masks/000000.png"
    path.write_bytes(b"\x89PNG garbage")
    with pytest.raises(SceneFormatError, match="corrupt mask") as e:
        open_scene(scene_dir).load_mask("cam_1", 0)
    assert str(path) in e.value.where


@pytest.mark.parametrize("how", ["garbage", "truncated", "empty", "npy"])
def test_corrupt_trajectory_npz(scene_dir, how):
    path = scene_dir / "pose_sets/ground_truth/trajectory.npz"
    data = path.read_bytes()
    if how == "npy":
        np.save(path.with_suffix(".tmp.npy"), np.zeros(3))
        bad = path.with_suffix(".tmp.npy").read_bytes()
        path.with_suffix(".tmp.npy").unlink()
    else:
        bad = {"garbage": b"PK\x03\x04 nonsense", "truncated": data[: len(data) // 2], "empty": b""}[how]
    path.write_bytes(bad)
    open_fails(scene_dir, "corrupt array file", path)


def test_trajectory_npz_missing_field(scene_dir):
    path = scene_dir / "pose_sets/ground_truth/trajectory.npz"
    np.savez(path, timestamps_ns=np.arange(3, dtype=np.int64))
    open_fails(scene_dir, "missing field 'T_world_from_rig'", path)


def rewrite_trajectory(scene_dir, name="ground_truth", **edits):
    path = scene_dir / f"pose_sets/{name}/trajectory.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(edits)
    np.savez(path, **arrays)
    return path, arrays


def test_non_finite_pose_in_trajectory(scene_dir):
    path = scene_dir / "pose_sets/ground_truth/trajectory.npz"
    with np.load(path) as z:
        T = z["T_world_from_rig"].copy()
    T[2, 0, 3] = np.nan
    rewrite_trajectory(scene_dir, T_world_from_rig=T)
    open_fails(scene_dir, "pose 2 is not finite", path, "T_world_from_rig")


def test_non_rigid_pose_in_trajectory(scene_dir):
    path = scene_dir / "pose_sets/original/trajectory.npz"
    with np.load(path) as z:
        T = z["T_world_from_rig"].copy()
    T[1, :3, :3] *= 2.0
    rewrite_trajectory(scene_dir, "original", T_world_from_rig=T)
    open_fails(scene_dir, "pose 1 is not a rigid transform", path, "T_world_from_rig")


def test_non_increasing_timestamps_in_trajectory(scene_dir):
    path = scene_dir / "pose_sets/ground_truth/trajectory.npz"
    with np.load(path) as z:
        t = z["timestamps_ns"].copy()
    t[3] = t[2]
    rewrite_trajectory(scene_dir, timestamps_ns=t)
    open_fails(scene_dir, "not strictly increasing at index 3", path, "timestamps_ns")


def test_non_increasing_sensor_timestamps(scene_dir):
    path = scene_dir / "sensors/cam_0/timestamps_ns.npy"
    t = np.load(path)
    np.save(path, t[::-1].copy())
    open_fails(scene_dir, "not strictly increasing at index 1", path)


def test_float_sensor_timestamps(scene_dir):
    path = scene_dir / "sensors/lidar/timestamps_ns.npy"
    np.save(path, np.load(path).astype(np.float64))
    open_fails(scene_dir, "1-D integer array", path)


@pytest.mark.parametrize("how", ["garbage", "truncated", "empty"])
def test_corrupt_timestamps_npy(scene_dir, how):
    path = scene_dir / "sensors/cam_1/timestamps_ns.npy"
    data = path.read_bytes()
    path.write_bytes({"garbage": b"\x93NUMPY\x01\x00{'descr': <i8", "truncated": data[:70], "empty": b""}[how])
    open_fails(scene_dir, "corrupt array file", path)


def test_corrupt_scan(scene_dir):
    path = scene_dir / "sensors/lidar/data/000002.npy"
    path.write_bytes(path.read_bytes()[:100])
    s = open_scene(scene_dir)
    with pytest.raises(SceneFormatError, match="corrupt array file") as e:
        s.load_points("lidar", 2)
    assert str(path) in e.value.where
    np.save(path, np.zeros((5, 3), np.float32))
    with pytest.raises(SceneFormatError, match=r"expected \(N, 4\) float32"):
        s.load_points("lidar", 2)


def test_corrupt_boxes_npz(scene_dir):
    path = scene_dir / "boxes.npz"
    path.write_bytes(b"junk")
    s = open_scene(scene_dir)
    with pytest.raises(SceneFormatError, match="corrupt array file") as e:
        s.boxes()
    assert str(path) in e.value.where


def test_corrupt_subsequences_json(scene_dir):
    path = scene_dir / "subsequences.json"
    path.write_text('[{"id": "000"}]')
    with pytest.raises(SceneFormatError, match="invalid subsequence") as e:
        open_scene(scene_dir).subsequences()
    assert str(path) in e.value.where
    path.write_text('{"id": "000"}')
    with pytest.raises(SceneFormatError, match="expected a list"):
        open_scene(scene_dir).subsequences()


def test_pose_set_json_problems(scene_dir):
    path = scene_dir / "pose_sets/ground_truth/pose_set.json"
    good = json.loads(path.read_text())
    del good["T_rig_from_sensor"]["cam_1"]
    path.write_text(json.dumps(good))
    open_fails(scene_dir, r"no extrinsic for sensors \['cam_1'\]", path)
    good = json.loads((scene_dir / "pose_sets/original/pose_set.json").read_text())
    good["name"] = "ground_truth"
    good["T_rig_from_sensor"]["cam_1"][0][0] = 5.0
    path.write_text(json.dumps(good))
    open_fails(scene_dir, "not a rigid transform", path, "T_rig_from_sensor[cam_1]")
    good["T_rig_from_sensor"]["cam_1"] = [[1, 2], [3, 4]]
    path.write_text(json.dumps(good))
    open_fails(scene_dir, "expected a 4x4 matrix", path, "T_rig_from_sensor.cam_1")
    del good["reference_sensor"]
    path.write_text(json.dumps(good))
    open_fails(scene_dir, "missing field 'reference_sensor'", path)


def test_sensor_trajectories_problems(scene_dir):
    s = open_scene(scene_dir)
    ps = s.pose_set("original").copy("per_frame")
    t = s.frames("cam_0").timestamps_ns
    ps.sensor_trajectories["cam_0"] = Trajectory(t, ps.T_world_from_sensor("cam_0", t))
    s.write_pose_set(ps)
    assert np.array_equal(open_scene(scene_dir).pose_set("per_frame").T_world_from_sensor("cam_0", t),
                          ps.T_world_from_sensor("cam_0", t))
    path = scene_dir / "pose_sets/per_frame/sensor_trajectories.npz"
    np.savez(path, **{"cam_0.timestamps_ns": t})
    open_fails(scene_dir, "missing field 'cam_0.T_world_from_sensor'", path)
    T = ps.sensor_trajectories["cam_0"].T_world_from_x.copy()
    T[1, 2, 2] = np.inf
    np.savez(path, **{"cam_0.timestamps_ns": t, "cam_0.T_world_from_sensor": T})
    open_fails(scene_dir, "pose 1 is not finite", path, "cam_0.T_world_from_sensor")


# --- writes are atomic ------------------------------------------------------------------------------------------

def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


def test_exception_inside_writer_leaves_nothing(tmp_path):
    out = tmp_path / "scene"
    with pytest.raises(RuntimeError, match="boom"):
        with SceneWriter(out, name="x", reference_sensor="lidar") as w:
            w.add_sensor(lidar_sensor(), np.array([1, 2], dtype=np.int64))
            w.write_points("lidar", 0, np.zeros((3, 4)))
            raise RuntimeError("boom")
    assert not out.exists()
    assert leftovers(tmp_path) == []


def test_incomplete_scene_is_not_written(tmp_path):
    out = tmp_path / "scene"
    with pytest.raises(DriveposeError, match="1 of 2 frames were not written"):
        with SceneWriter(out, name="x", reference_sensor="lidar") as w:
            w.add_sensor(lidar_sensor(), np.array([1, 2], dtype=np.int64))
            w.write_points("lidar", 0, np.zeros((3, 4)))
    assert not out.exists() and leftovers(tmp_path) == []
    with pytest.raises(DriveposeError, match="needs an 'original' pose set"):
        with SceneWriter(out, name="x", reference_sensor="lidar") as w:
            w.add_sensor(lidar_sensor(), np.array([1], dtype=np.int64))
            w.write_points("lidar", 0, np.zeros((3, 4)))
    assert leftovers(tmp_path) == []


def test_writer_refuses_bad_data(tmp_path):
    with pytest.raises(DriveposeError):
        with SceneWriter(tmp_path / "s", name="x", reference_sensor="cam_0") as w:
            w.add_sensor(camera_sensor(), np.array([1, 2], dtype=np.int64))
            w.write_image("cam_0", 0, np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(DriveposeError, match="non-finite points"):
        with SceneWriter(tmp_path / "s", name="x", reference_sensor="lidar") as w:
            w.add_sensor(lidar_sensor(), np.array([1], dtype=np.int64))
            w.write_points("lidar", 0, np.full((2, 4), np.nan))
    with pytest.raises(DriveposeError, match="not strictly increasing"):
        with SceneWriter(tmp_path / "s", name="x", reference_sensor="lidar") as w:
            w.add_sensor(lidar_sensor(), np.array([2, 1], dtype=np.int64))
    assert leftovers(tmp_path) == []


def test_existing_scene_survives_a_failed_rewrite(scene_dir):
    before = (scene_dir / "scene.json").read_text()
    with pytest.raises(RuntimeError):
        with SceneWriter(scene_dir, name="x", reference_sensor="lidar", overwrite=True):
            raise RuntimeError("interrupted")
    assert (scene_dir / "scene.json").read_text() == before
    open_scene(scene_dir)
    with pytest.raises(FileExistsError):
        make_scene(scene_dir)
    assert (scene_dir / "scene.json").read_text() == before
    assert leftovers(scene_dir.parent) == [scene_dir.name]
    make_scene(scene_dir, n_frames=2, overwrite=True)
    assert len(open_scene(scene_dir).frames("lidar")) == 2
    assert leftovers(scene_dir.parent) == [scene_dir.name]


# --- pose sets side by side ---------------------------------------------------------------------------------------

def test_pose_sets_side_by_side(scene_dir):
    s = open_scene(scene_dir)
    assert s.pose_sets() == ["ground_truth", "original"]
    refined = perturbed(s.pose_set("original"), "refined", seed=7)
    s.write_pose_set(refined)
    s2 = open_scene(scene_dir)
    assert s2.pose_sets() == ["ground_truth", "original", "refined"]
    got = s2.pose_set("refined")
    for sensor in s2.sensors:
        np.testing.assert_array_equal(got.extrinsics[sensor], refined.extrinsics[sensor])  # float64, bit for bit
        np.testing.assert_array_equal(s2.pose_set("original").extrinsics[sensor],
                                      s.pose_set("original").extrinsics[sensor])
    np.testing.assert_array_equal(got.trajectory.T_world_from_x, refined.trajectory.T_world_from_x)
    assert got.metadata == refined.metadata
    with pytest.raises(DriveposeError, match="no pose set 'nope'"):
        s2.pose_set("nope")


@pytest.mark.parametrize("name", ["original", "ground_truth"])
def test_protected_pose_sets_are_never_overwritten(scene_dir, name):
    s = open_scene(scene_dir)
    before = (scene_dir / f"pose_sets/{name}/trajectory.npz").read_bytes()
    other = perturbed(s.pose_set("original"), name, seed=3)
    for overwrite in (False, True):
        with pytest.raises(DriveposeError, match="is protected"):
            s.write_pose_set(other, overwrite=overwrite)
    assert (scene_dir / f"pose_sets/{name}/trajectory.npz").read_bytes() == before


def test_overwrite_other_pose_sets_only_when_asked(scene_dir):
    s = open_scene(scene_dir)
    first = perturbed(s.pose_set("original"), "mine", seed=1)
    second = perturbed(s.pose_set("original"), "mine", seed=2)
    s.write_pose_set(first)
    with pytest.raises(DriveposeError, match="exists"):
        s.write_pose_set(second)
    np.testing.assert_array_equal(s.pose_set("mine").extrinsics["cam_0"], first.extrinsics["cam_0"])
    s.write_pose_set(second, overwrite=True)
    np.testing.assert_array_equal(s.pose_set("mine").extrinsics["cam_0"], second.extrinsics["cam_0"])
    assert leftovers(scene_dir / "pose_sets") == ["ground_truth", "mine", "original"]


def test_pose_set_must_cover_the_scene_sensors(scene_dir):
    s = open_scene(scene_dir)
    ps = s.pose_set("original")
    partial = PoseSet("partial", "lidar", {"lidar": ps.extrinsics["lidar"]}, ps.trajectory)
    with pytest.raises(DriveposeError, match="sensors differ"):
        s.write_pose_set(partial)
    assert not (scene_dir / "pose_sets/partial").exists()


@pytest.mark.parametrize("name", ["", ".", "..", "../escape", "a/b", ".hidden", " padded"])
def test_pose_set_names_stay_inside_pose_sets(scene_dir, name):
    s = open_scene(scene_dir)
    o = s.pose_set("original")
    ps = PoseSet(name, o.reference_sensor, dict(o.extrinsics), o.trajectory)
    with pytest.raises(DriveposeError, match="invalid pose set name"):
        s.write_pose_set(ps, overwrite=True)
    assert s.pose_sets() == ["ground_truth", "original"]
    assert sorted(p.name for p in scene_dir.iterdir()) == ["boxes.npz", "pose_sets", "scene.json", "sensors",
                                                         "subsequences.json"]


def test_trajectory_helper_is_valid():
    tr = rig_trajectory(10)
    assert se3.is_rigid(tr.T_world_from_x).all()
    assert tr.travelled_distance()[-1] == pytest.approx(9.0, rel=1e-6)


def test_mei_camera_round_trips_and_bad_models_are_refused(scene_dir):
    meta = json.loads((scene_dir / "scene.json").read_text())
    mei = {"xi": 2.2, "k1": 0.02, "k2": 1.6, "p1": 4e-4, "p2": 4e-4}
    meta["sensors"]["cam_0"].update(camera_model="mei", distortion=mei)
    (scene_dir / "scene.json").write_text(json.dumps(meta))
    camera = open_scene(scene_dir).sensors["cam_0"].camera
    assert camera.model == "mei" and camera.xi == 2.2 and camera.distortion == mei
    meta["sensors"]["cam_0"]["distortion"] = {"k1": 0.02}  # no xi
    (scene_dir / "scene.json").write_text(json.dumps(meta))
    open_fails(scene_dir, "model mei needs a finite mirror parameter xi", scene_dir / "scene.json", "sensors.cam_0")
    meta["sensors"]["cam_0"]["camera_model"] = "kannala_brandt"
    (scene_dir / "scene.json").write_text(json.dumps(meta))
    open_fails(scene_dir, "unknown camera model", scene_dir / "scene.json", "sensors.cam_0")
