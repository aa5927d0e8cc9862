"""`drivepose export` to nerfstudio, COLMAP, TUM and KITTI, staging/overwrite rules, dispatch and CLI."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scene_helpers import make_scene

from drivepose import open_scene
from drivepose.errors import DriveposeError
from drivepose.export import ExportOptions, export_scene
from drivepose.export.trajectory_files import read_kitti, read_tum
from drivepose.geometry import se3
from drivepose.model import PoseSet, Subsequence, Trajectory
from drivepose.progress import NullProgress

GL = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    base = tmp_path_factory.mktemp("export")
    t0 = 1_600_000_000_000_000_000
    subs = [Subsequence("000", t0, t0 + 200_000_000, 2.0, 0, 2)]
    return open_scene(make_scene(base / "scene", n_frames=5, cameras=2, masks=True, subsequences=subs,
                                 pose_sets=("original", "refined")))


def cam_poses(scene, pose_set: str = "original"):
    ps = scene.pose_set(pose_set)
    return {(c, i): ps.T_world_from_sensor(c, f.timestamp_ns)[0] for c in scene.cameras()
            for i, f in enumerate(scene.frames(c))}


def test_nerfstudio_transforms(scene, tmp_path):
    out = tmp_path / "ns"
    summary = export_scene(scene, "refined", "nerfstudio", out, NullProgress())
    assert Path(summary["path"]) == out / "transforms.json"
    doc = json.loads((out / "transforms.json").read_text())
    assert doc["camera_model"] == "PINHOLE" and len(doc["frames"]) == 10
    origin = np.asarray(json.loads((out / "drivepose_export.json").read_text())["origin"])
    np.testing.assert_allclose(np.asarray(doc["applied_transform"]), np.c_[np.eye(3), -origin])
    expected = cam_poses(scene, "refined")
    for fr in doc["frames"]:
        cam, idx = fr["camera"], int(Path(fr["file_path"]).stem.rsplit("_", 1)[1])  # images/<camera>_<index>.png
        assert fr["file_path"] == f"images/{cam}_{idx:06d}.png" and fr["mask_path"] == f"masks/{cam}_{idx:06d}.png"
        c2w = expected[(cam, idx)].copy()
        c2w[:3, 3] -= origin
        np.testing.assert_allclose(np.asarray(fr["transform_matrix"]), c2w @ GL, atol=1e-12)  # OpenGL axes
        K = scene.sensors[cam].K
        assert (fr["fl_x"], fr["fl_y"], fr["cx"], fr["cy"]) == (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        assert (fr["w"], fr["h"]) == (32, 24)
        image = out / fr["file_path"]
        assert image.is_symlink() and image.resolve() == scene.frames(cam)[idx].path.resolve()
        keep = np.asarray(Image.open(out / fr["mask_path"]))  # white = use, black = ignore
        np.testing.assert_array_equal(keep == 0, scene.load_mask(cam, idx))


def test_nerfstudio_opencv_model_and_no_recenter(tmp_path):
    d = {"k1": -0.1, "k2": 0.01, "p1": 0.001, "p2": -0.002, "k3": 0.003}
    scene = open_scene(make_scene(tmp_path / "scene", n_frames=2, cameras=1, distortion=d))
    export_scene(scene, "original", "nerfstudio", tmp_path / "ns", options=ExportOptions(recenter=False,
                                                                                        copy_images=True))
    doc = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    assert doc["camera_model"] == "OPENCV" and "applied_transform" not in doc
    fr = doc["frames"][0]
    assert {k: fr[k] for k in d} == d and "mask_path" not in fr
    assert not (tmp_path / "ns" / fr["file_path"]).is_symlink()
    np.testing.assert_allclose(np.asarray(fr["transform_matrix"]) @ GL, cam_poses(scene)[("cam_0", 0)])


def test_colmap_model_reads_back_with_rigs(scene, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    out = tmp_path / "colmap"
    export_scene(scene, "refined", "colmap", out, NullProgress())
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(rec.images) == 10 and len(rec.rigs) == 1 and len(rec.frames) == 5  # both cameras share a frame
    origin = np.asarray(json.loads((out / "drivepose_export.json").read_text())["origin"])
    expected = cam_poses(scene, "refined")
    for im in rec.images.values():
        cam, idx = im.name.split("/")[0], int(Path(im.name).stem)
        T = expected[(cam, idx)].copy()
        T[:3, 3] -= origin
        np.testing.assert_allclose(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]), se3.inverse(T),
                                   atol=1e-9)
        assert (out / "images" / im.name).is_file() and (out / "masks" / f"{im.name}.png").is_file()
        camera = rec.cameras[im.camera_id]
        K = scene.sensors[cam].K
        assert camera.model.name == "PINHOLE"
        np.testing.assert_allclose(camera.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    text = (out / "sparse" / "0" / "images.txt").read_text().splitlines()
    data = [line for line in text if not line.startswith("#")]
    assert all(line == "" for line in data[1::2])  # the POINTS2D line is empty (known poses)
    assert (out / "sparse" / "0" / "points3D.txt").read_text().count("\n") == 3  # header only


def test_colmap_per_image_poses_get_trivial_rigs(scene, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    ps = scene.pose_set("original")
    t = scene.frames("cam_1").timestamps_ns
    moved = ps.T_world_from_sensor("cam_1", t) @ se3.make(np.eye(3), [0.0, 0.2, 0.0])
    per_image = PoseSet("per_image", ps.reference_sensor, dict(ps.extrinsics), ps.trajectory,
                        {"cam_1": Trajectory(t, moved)})
    export_scene(scene, per_image, "colmap", tmp_path / "c", options=ExportOptions(recenter=False))
    rec = pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0"))
    assert len(rec.rigs) == 2 and len(rec.frames) == 10
    for im in rec.images.values():
        if im.name.startswith("cam_1/"):
            k = int(Path(im.name).stem)
            np.testing.assert_allclose(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]),
                                       se3.inverse(moved[k]), atol=1e-9)


def test_tum_and_kitti_trajectories(scene, tmp_path):
    export_scene(scene, "original", "tum", tmp_path / "tum")
    seconds, T = read_tum(tmp_path / "tum" / "lidar_tum.txt")
    t = scene.frames("lidar").timestamps_ns
    np.testing.assert_allclose(seconds, t * 1e-9, rtol=0, atol=1e-6)
    assert (tmp_path / "tum" / "lidar_tum.txt").read_text().split("\n")[1].split()[0] == f"{t[0] // 10**9}." \
        f"{t[0] % 10**9:09d}"
    np.testing.assert_allclose(T, scene.pose_set("original").T_world_from_sensor("lidar", t), atol=1e-9)
    export_scene(scene, "original", "kitti", tmp_path / "kitti", options=ExportOptions(sensor="rig"))
    T = read_kitti(tmp_path / "kitti" / "rig_kitti.txt")
    np.testing.assert_allclose(T, scene.pose_set("original").trajectory.T_world_from_x, atol=1e-9)
    assert all(len(line.split()) == 12 for line in (tmp_path / "kitti" / "rig_kitti.txt").read_text().splitlines())
    times = (tmp_path / "kitti" / "rig_kitti_times.txt").read_text().split()
    assert len(times) == len(T)
    export_scene(scene, "original", "tum", tmp_path / "sub", options=ExportOptions(sensor="cam_1", subsequence="000"))
    seconds, _ = read_tum(tmp_path / "sub" / "cam_1_tum.txt")
    assert len(seconds) == 2  # cam_1 frames inside [t0, t0 + 200 ms]


def test_existing_files_need_overwrite_and_failures_leave_out_alone(scene, tmp_path):
    out = tmp_path / "out"
    export_scene(scene, "original", "tum", out)
    before = (out / "lidar_tum.txt").read_text()
    with pytest.raises(DriveposeError, match="already exist.*--overwrite"):
        export_scene(scene, "refined", "tum", out, options=ExportOptions(recenter=True))
    assert (out / "lidar_tum.txt").read_text() == before
    export_scene(scene, "refined", "tum", out, options=ExportOptions(recenter=True), overwrite=True)
    assert (out / "lidar_tum.txt").read_text() != before
    export_scene(scene, "original", "kitti", out)  # new files next to the old ones: fine
    assert {p.name for p in out.iterdir()} >= {"lidar_tum.txt", "lidar_kitti.txt"}
    with pytest.raises(DriveposeError, match="no camera 'cam_9'"):
        export_scene(scene, "original", "colmap", tmp_path / "bad", options=ExportOptions(cameras=["cam_9"]))
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging folder left behind
    with pytest.raises(DriveposeError, match="no subsequence '007'"):
        export_scene(scene, "original", "tum", tmp_path / "bad", options=ExportOptions(subsequence="007"))
    with pytest.raises(DriveposeError, match="into the scene itself"):
        export_scene(scene, "original", "tum", scene.path / "x")


def test_dataset_formats_dispatch_to_the_adapter_of_the_scene(scene, tmp_path):
    with pytest.raises(DriveposeError, match="converted by adapter 'scene_helpers', not 'kitti360'"):
        export_scene(scene, "original", "kitti360", tmp_path / "k")
    with pytest.raises(DriveposeError, match="unknown export format 'ply'"):
        export_scene(scene, "original", "ply", tmp_path / "p")
    assert not (tmp_path / "k").exists()


def test_cli_export(scene, tmp_path, capsys):
    from drivepose.cli.main import main

    out = tmp_path / "cli"
    assert main(["export", str(scene.path), "--poses", "refined", "--format", "colmap", "--out", str(out),
                 "--cameras", "cam_0", "--subsequence", "000", "--copy-images", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["format"] == "colmap" and summary["pose_set"] == "refined"
    images = sorted(p.name for p in (out / "images" / "cam_0").iterdir())
    assert images == ["000000.png", "000001.png"] and not (out / "images" / "cam_1").exists()
    assert main(["export", str(scene.path), "--format", "obj", "--out", str(tmp_path / "x")]) == 2
    assert main(["export", str(scene.path), "--poses", "nope", "--format", "tum", "--out", str(tmp_path / "y")]) == 1
    assert "no pose set 'nope'" in capsys.readouterr().err
