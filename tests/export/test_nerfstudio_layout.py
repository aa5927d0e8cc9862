"""A nerfstudio export as nerfstudio's own tools read it: unique image names for the downscale lookup, the LiDAR
points as `ply_file_path` in the frame of the poses, and relative links that survive a move.

The lookup rules are nerfstudio's, from `nerfstudio/data/dataparsers/nerfstudio_dataparser.py` (nerfstudio 1.1.5):
- `Nerfstudio._get_fname(filepath, data_dir, downsample_folder_prefix="images_")` returns
  `data_dir / f"{prefix}{factor}" / filepath.name` for a downscale factor > 1, else `data_dir / filepath`; masks use
  the prefix `masks_`. `ns-process-data` writes those folders by basename too
  (`nerfstudio/process_data/process_data_utils.py`, `downscale_images`: `images_N/<f.name>`).
- `_generate_dataparser_outputs` reads `data_dir / meta["ply_file_path"]` (`data_dir` = the folder of
  transforms.json) with `open3d.io.read_point_cloud`, and applies to the points the same orient/centre transform
  and scale as to the `transform_matrix` poses: the points must be in the poses' frame.
When nerfstudio is installed, the last test runs its parser on the export.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path, PurePath

import numpy as np
import pytest
from scene_helpers import make_scene

from drivepose import open_scene
from drivepose.dynamic import points_in_boxes
from drivepose.export import export_scene
from drivepose.export._common import camera_frames
from drivepose.geometry import se3
from drivepose.model import Boxes


def nerfstudio_fname(data_dir: Path, file_path: str, factor: int, prefix: str = "images_") -> Path:
    """`Nerfstudio._get_fname` with a fixed downscale factor."""
    path = PurePath(file_path)
    return data_dir / f"{prefix}{factor}" / path.name if factor > 1 else data_dir / path


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """x y z and red green blue of a binary little-endian PLY (open3d's reader when it is installed)."""
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        cloud = o3d.io.read_point_cloud(str(path))
        return np.asarray(cloud.points), np.rint(np.asarray(cloud.colors) * 255).astype(np.uint8)
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    lines = header.decode().splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    names = [(line.split()[2], "<f4" if line.split()[1] == "float" else "<f8" if line.split()[1] == "double"
              else "u1") for line in lines if line.startswith("property")]
    vertices = np.frombuffer(body, dtype=names)
    return np.stack([vertices[a] for a in "xyz"], 1).astype(np.float64), \
        np.stack([vertices[c] for c in ("red", "green", "blue")], 1)


def world_points(scene, pose_set: str, origin: np.ndarray) -> np.ndarray:
    """Every scan's points in the world minus `origin`, with the scan time as a 4th column."""
    ps = scene.pose_set(pose_set)
    frames = scene.frames("lidar")
    rows = []
    for i, t in enumerate(frames.timestamps_ns):
        world = se3.transform_points(ps.T_world_from_sensor("lidar", t)[0], scene.load_points("lidar", i)[:, :3])
        rows.append(np.c_[world - origin, np.full(len(world), float(t))])
    return np.concatenate(rows)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    base = tmp_path_factory.mktemp("ns_layout") / "base"
    scene = open_scene(make_scene(base / "scene", n_frames=4, cameras=2, masks=True, points_per_scan=200,
                                  pose_sets=("original", "refined")))
    out = base / "export"
    export_scene(scene, "refined", "nerfstudio", out)
    return scene, out, json.loads((out / "transforms.json").read_text())


def test_image_and_mask_names_are_unique_for_the_downscale_lookup(exported, tmp_path):
    scene, out, doc = exported
    frames = doc["frames"]
    assert len(frames) == 8 and len({PurePath(f["file_path"]).name for f in frames}) == 8
    assert len({PurePath(f["mask_path"]).name for f in frames}) == 8
    # the per-camera folders of CameraFrame.image_name (COLMAP's layout) would collide by basename
    assert len({PurePath(f.image_name).name for f in camera_frames(scene, scene.pose_set("refined"))}) == 4
    data_dir = tmp_path / "data"
    shutil.copytree(out, data_dir, symlinks=False)
    for folder in ("images", "masks"):  # what a downscale by 2 writes: <folder>_2/<basename>
        (data_dir / f"{folder}_2").mkdir()
        for path in (data_dir / folder).iterdir():
            shutil.copyfile(path, data_dir / f"{folder}_2" / path.name)
    for f in frames:
        camera, index = f["camera"], int(PurePath(f["file_path"]).stem.rsplit("_", 1)[1])
        image = nerfstudio_fname(data_dir, f["file_path"], 2)
        assert image.read_bytes() == scene.frames(camera)[index].path.read_bytes()
        assert nerfstudio_fname(data_dir, f["mask_path"], 2, "masks_").read_bytes() == \
            (data_dir / f["mask_path"]).read_bytes()


def test_the_lidar_points_lie_in_the_frame_of_the_poses(exported):
    scene, out, doc = exported
    assert doc["ply_file_path"] == "lidar_points.ply"
    xyz, rgb = read_ply(out / doc["ply_file_path"])  # data_dir / meta["ply_file_path"]
    origin = -np.asarray(doc["applied_transform"])[:, 3]
    expected = world_points(scene, "refined", origin)
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(expected[:, :3]).query(xyz)
    assert len(xyz) == len(expected) and distance.max() < 1e-4  # every point, float32 in recentred metres
    c2w = np.asarray(doc["frames"][0]["transform_matrix"])
    ref = scene.pose_set("refined").T_world_from_sensor(doc["frames"][0]["camera"],
                                                        doc["frames"][0]["timestamp_ns"])[0]
    np.testing.assert_allclose(c2w[:3, 3], ref[:3, 3] - origin, atol=1e-9)  # the poses share that origin
    assert rgb.dtype == np.uint8 and rgb.shape == xyz.shape


def test_a_point_takes_the_colour_of_the_camera_that_sees_it(exported):
    scene, out, doc = exported
    xyz, rgb = read_ply(out / doc["ply_file_path"])
    origin = -np.asarray(doc["applied_transform"])[:, 3]
    expected = world_points(scene, "refined", origin)
    from scipy.spatial import cKDTree

    _, match = cKDTree(expected[:, :3]).query(xyz)
    ps = scene.pose_set("refined")
    seen = np.zeros(len(xyz), bool)
    for camera in scene.cameras():  # in export order: the first camera that sees a point gives its colour
        cam_t = scene.frames(camera).timestamps_ns
        model = scene.sensors[camera].camera
        for k in np.flatnonzero(~seen):
            point, t = expected[match[k], :3], expected[match[k], 3]
            i = int(np.argmin(np.abs(cam_t - t)))
            T_world_from_camera = ps.T_world_from_sensor(camera, cam_t[i])[0]
            uv, front = model.project(se3.transform_points(se3.inverse(T_world_from_camera), point + origin)[None])
            if front[0] and model.in_image(uv)[0]:
                col, row = np.clip(np.rint(uv[0]).astype(int), 0, [model.width - 1, model.height - 1])
                assert tuple(rgb[k]) == tuple(scene.load_image(camera, i)[row, col])
                seen[k] = True
    assert seen.any() and (rgb[~seen] == 128).all()


def test_points_of_moving_objects_are_left_out(tmp_path):
    probe = open_scene(make_scene(tmp_path / "probe", n_frames=3))  # the same drive, without boxes
    times = probe.frames("lidar").timestamps_ns
    T_box = probe.pose_set("original").T_world_from_sensor("lidar", times)  # a 20 m box riding on the LiDAR
    boxes = Boxes(times, np.zeros(len(times), np.int64), T_box, np.tile([20.0, 20.0, 20.0], (len(times), 1)),
                  np.ones(len(times), bool), np.array(["car"] * len(times)))
    scene = open_scene(make_scene(tmp_path / "scene", n_frames=3, boxes=boxes, points_per_scan=300))
    export_scene(scene, "original", "nerfstudio", tmp_path / "out")
    doc = json.loads((tmp_path / "out" / "transforms.json").read_text())
    xyz, _ = read_ply(tmp_path / "out" / doc["ply_file_path"])
    origin = -np.asarray(doc["applied_transform"])[:, 3]
    expected = world_points(scene, "original", origin)
    from scipy.spatial import cKDTree

    distance, match = cKDTree(expected[:, :3]).query(xyz)
    assert distance.max() < 1e-4 and 0 < len(xyz) < len(expected)
    from drivepose.dynamic import boxes_at

    for t in times:  # each scan without the points inside the box at its own time
        own = expected[match, 3] == float(t)
        inside = points_in_boxes(expected[:, :3] + origin, boxes_at(boxes, int(t)), 0.5) & (expected[:, 3] == float(t))
        assert own.any() and inside.any() and not points_in_boxes(xyz[own] + origin, boxes_at(boxes, int(t)),
                                                                 0.5).any()


def test_image_links_are_relative_and_survive_moving_the_folder(exported, tmp_path):
    scene, out, doc = exported
    for f in doc["frames"]:
        assert (out / f["file_path"]).is_symlink() and not os.path.isabs(os.readlink(out / f["file_path"]))
    moved = tmp_path / "elsewhere"
    shutil.copytree(out.parent, moved, symlinks=True)  # scene and export, links kept as links
    for f in doc["frames"]:
        camera, index = f["camera"], int(PurePath(f["file_path"]).stem.rsplit("_", 1)[1])
        link = moved / "export" / f["file_path"]
        assert link.resolve() == (moved / "scene" / scene.frames(camera)[index].path.relative_to(scene.path)).resolve()
        assert link.read_bytes() == scene.frames(camera)[index].path.read_bytes()


def test_nerfstudio_parses_the_export(exported):
    pytest.importorskip("nerfstudio.data.dataparsers.nerfstudio_dataparser")
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    scene, out, doc = exported
    config = NerfstudioDataParserConfig(data=out, load_3D_points=True, downscale_factor=1, eval_mode="all")
    outputs = config.setup().get_dataparser_outputs("train")
    assert len(outputs.image_filenames) == len(doc["frames"]) and len(outputs.mask_filenames) == len(doc["frames"])
    assert len(outputs.metadata["points3D_xyz"]) == len(read_ply(out / doc["ply_file_path"])[0])


def test_the_cloud_keeps_the_earliest_point_per_voxel_across_scans_and_compactions(monkeypatch):
    from drivepose.export import lidar_points

    monkeypatch.setattr(lidar_points._VoxelCloud, "COMPACT_EVERY", 3)
    monkeypatch.setattr(lidar_points, "MAX_POINTS", 3)
    cloud = lidar_points._VoxelCloud()
    scans = [np.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0], [5.0, 0.0, 0.0]]),  # two points share a 10 cm cell
             np.array([[0.05, 0.05, 0.05], [-3.0, 1.0, 2.0]]),  # the first cell again, and a new one
             np.array([[7.0, 0.0, 0.0], [9.0, 0.0, 0.0]])]
    for k, xyz in enumerate(scans):
        keep = cloud.first_per_cell(xyz)
        cloud.add(xyz[keep], np.full((len(keep), 3), k, np.uint8))
    xyz, rgb = cloud.result()
    assert len(xyz) == 3  # 5 cells, a seeded subset of MAX_POINTS
    full = lidar_points._VoxelCloud()
    for k, scan in enumerate(scans):
        full.add(scan, np.full((len(scan), 3), k, np.uint8))
    monkeypatch.setattr(lidar_points, "MAX_POINTS", 10)
    xyz, rgb = full.result()
    assert len(xyz) == 5 and tuple(xyz[0]) == (0.01, 0.0, 0.0) and rgb[0, 0] == 0  # the earliest of the cell
