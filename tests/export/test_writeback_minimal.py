"""Dataset write-back writes only what changes: `drivepose export --format kitti360|nuscenes|pandaset|waymo` puts the
pose and calibration files a pose set changes at the dataset's relative paths, plus README.md (how to overlay them),
and reads the dataset without touching it.

Each round trip: convert a tiny fixture, export a modified pose set into an empty folder, overlay the written files
on a copy of the fixture, convert again and compare with the exported pose set. When rsync is installed, the
README's own commands (overlay with a backup, undo, merged view) are run as written.
"""
from __future__ import annotations

import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivepose import open_scene
from drivepose.export import ExportOptions, export_scene
from drivepose.export.overlay import README
from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory
from drivepose.progress import NullProgress

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "adapters"))  # the fixture builders

import fixtures_kitti360 as fx_kitti360
import fixtures_nuscenes as fx_nuscenes

KITTI360_FILES = {f"data_poses/{fx_kitti360.SEQ}/poses.txt", f"data_poses/{fx_kitti360.SEQ}/cam0_to_world.txt",
                  "calibration/calib_cam_to_pose.txt", "calibration/calib_cam_to_velo.txt"}
NUSCENES_FILES = {f"{fx_nuscenes.VERSION}/ego_pose.json", f"{fx_nuscenes.VERSION}/calibrated_sensor.json"}


# --- helpers -----------------------------------------------------------------------------------------------------

def snapshot(root: Path) -> dict[str, str]:
    """Every entry under `root`: relative path -> content hash (files) or link target (symlinks)."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_symlink():
            out[rel] = "-> " + os.readlink(path)
        elif path.is_file():
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def regular_files(root: Path) -> set[str]:
    return {k for k, v in snapshot(root).items() if not v.startswith("-> ")}


def links(root: Path) -> set[str]:
    return {k for k, v in snapshot(root).items() if v.startswith("-> ")}


def overlay(export_dir: Path, dataset: Path) -> None:
    """What the README's overlay does: every regular file but the README replaces the dataset's one."""
    for rel in regular_files(export_dir) - {README}:
        (dataset / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(export_dir / rel, dataset / rel)


def perturbed(ps: PoseSet, name: str, seed: int, keep_reference: bool = False) -> PoseSet:
    rng = np.random.default_rng(seed)
    ext = {s: (T if keep_reference and s == ps.reference_sensor else T @ se3.random_perturbation(rng, 0.5, 0.04))
           for s, T in ps.extrinsics.items()}
    T = np.stack([P @ se3.random_perturbation(rng, 0.2, 0.03) for P in ps.trajectory.T_world_from_x])
    return PoseSet(name, ps.reference_sensor, ext, Trajectory(ps.trajectory.timestamps_ns.copy(), T), metadata={})


def assert_same_poses(again: PoseSet, expected: PoseSet, sensors) -> None:
    for s in sensors:
        np.testing.assert_allclose(again.T_rig_from_sensor(s), expected.T_rig_from_sensor(s), atol=1e-9)
    np.testing.assert_array_equal(again.trajectory.timestamps_ns, expected.trajectory.timestamps_ns)
    np.testing.assert_allclose(again.trajectory.T_world_from_x, expected.trajectory.T_world_from_x, atol=1e-9)


def readme_commands(export_dir: Path) -> list[str]:
    """The indented shell lines of the README: overlay, undo, merged view."""
    return [line.strip() for line in (export_dir / README).read_text().splitlines() if line.startswith("    ")]


# --- KITTI-360 ---------------------------------------------------------------------------------------------------

def convert_kitti360(root: Path, out: Path, **options):
    from drivepose_adapters.kitti360 import Config, Kitti360Adapter

    options.setdefault("subsequence_first_frame", 0)
    options.setdefault("subsequence_length_m", 1.0)
    return open_scene(Kitti360Adapter(Config(**options)).convert(root, fx_kitti360.SEQ, out, NullProgress()))


@pytest.fixture
def kitti360(tmp_path):
    """A fixture dataset, a scene of it with a refined pose set, and the dataset's snapshot before the export."""
    truth = fx_kitti360.make_kitti360(tmp_path / "KITTI-360")
    scene = convert_kitti360(truth.root, tmp_path / "scene")
    scene.write_pose_set(perturbed(scene.pose_set("original"), "refined", seed=3))
    return truth, scene, snapshot(truth.root)


def test_kitti360_writes_only_the_changed_files_and_a_readme(kitti360, tmp_path):
    truth, scene, before = kitti360
    summary = export_scene(scene, "refined", "kitti360", tmp_path / "out", NullProgress())
    out = tmp_path / "out"
    assert regular_files(out) == KITTI360_FILES | {README} and not links(out)
    assert summary["files"] == len(KITTI360_FILES) + 1
    assert snapshot(truth.root) == before  # the dataset is only read
    text = (out / README).read_text()
    assert str(truth.root.resolve()) in text and "cp -r" not in text
    assert all(f"`{rel}`" in text for rel in KITTI360_FILES)
    assert "`calibration/`" in text and "`data_poses/`" in text
    assert "`calibration/` is shared by every sequence" in text  # the kitti360 export's own note


def test_kitti360_overlay_converts_to_the_exported_pose_set(kitti360, tmp_path):
    truth, scene, before = kitti360
    export_scene(scene, "refined", "kitti360", tmp_path / "out", NullProgress())
    merged = tmp_path / "merged"
    shutil.copytree(truth.root, merged)
    overlay(tmp_path / "out", merged)
    changed = {rel for rel, digest in snapshot(merged).items() if before.get(rel) != digest}
    assert changed <= KITTI360_FILES  # the overlay replaced nothing else
    again = convert_kitti360(merged, tmp_path / "again").pose_set("original")
    assert_same_poses(again, scene.pose_set("refined"), ("image_00", "image_01", "velodyne"))


def test_kitti360_keeps_the_dataset_lines_of_frames_outside_the_scene(tmp_path):
    truth = fx_kitti360.make_kitti360(tmp_path / "KITTI-360")
    part = convert_kitti360(truth.root, tmp_path / "part", frames="3:7")  # posed frames 3, 4, 6 of 2..8
    refined = perturbed(part.pose_set("original"), "refined", seed=4)
    part.write_pose_set(refined)
    export_scene(part, "refined", "kitti360", tmp_path / "out", NullProgress())
    for name in ("poses.txt", "cam0_to_world.txt"):
        written = (tmp_path / "out" / "data_poses" / fx_kitti360.SEQ / name).read_text().splitlines()
        original = (truth.root / "data_poses" / fx_kitti360.SEQ / name).read_text().splitlines()
        assert [int(line.split()[0]) for line in written] == list(fx_kitti360.POSED)
        kept = [line for line in written if int(line.split()[0]) not in (3, 4, 6)]
        assert kept == [line for line in original if int(line.split()[0]) not in (3, 4, 6)]
    merged = tmp_path / "merged"
    shutil.copytree(truth.root, merged)
    overlay(tmp_path / "out", merged)
    again = convert_kitti360(merged, tmp_path / "again", frames="3:7").pose_set("original")
    assert_same_poses(again, refined, ("image_00", "image_01", "velodyne"))
    whole = convert_kitti360(merged, tmp_path / "whole").pose_set("original")  # frames 2, 7, 8 as they were
    t = whole.trajectory.timestamps_ns
    outside = np.isin(t, [truth.velodyne_ns[f] for f in (2, 7, 8)])
    np.testing.assert_allclose(whole.trajectory.T_world_from_x[outside],
                               np.stack([truth.T_world_from_rig[f] for f in (2, 7, 8)]), atol=1e-6)


def test_kitti360_refuses_to_write_into_the_dataset(kitti360, tmp_path):
    from drivepose.errors import DriveposeError

    truth, scene, before = kitti360
    for out in (truth.root, truth.root / "data_poses"):
        with pytest.raises(DriveposeError, match="refusing to export into the dataset"):
            export_scene(scene, "refined", "kitti360", out, NullProgress(), overwrite=True)
    assert snapshot(truth.root) == before


def test_kitti360_without_the_dataset_writes_the_scene_frames_and_says_so(kitti360, tmp_path):
    truth, scene, _ = kitti360
    moved = tmp_path / "elsewhere"
    truth.root.rename(moved)
    try:
        export_scene(scene, "refined", "kitti360", tmp_path / "out", NullProgress())
    finally:
        moved.rename(truth.root)
    text = (tmp_path / "out" / README).read_text()
    assert f"data_poses/{fx_kitti360.SEQ}/poses.txt** holds only the scene's frames" in text
    assert regular_files(tmp_path / "out") == KITTI360_FILES | {README}


@pytest.mark.skipif(shutil.which("rsync") is None, reason="rsync is not installed")
def test_kitti360_readme_commands_overlay_undo_and_merge(kitti360, tmp_path):
    truth, scene, before = kitti360
    out = tmp_path / "out"
    export_scene(scene, "refined", "kitti360", out, NullProgress())
    overlay_cmd, undo_cmd, merged_cmd = readme_commands(out)
    refined = scene.pose_set("refined")
    sensors = ("image_00", "image_01", "velodyne")

    subprocess.run(merged_cmd, shell=True, cwd=out, check=True)  # a symlink view: the dataset stays as it was
    assert snapshot(truth.root) == before
    merged = Path(shlex.split(merged_cmd.split("&&")[0])[-1])
    assert regular_files(merged) == KITTI360_FILES
    assert_same_poses(convert_kitti360(merged, tmp_path / "from-merged").pose_set("original"), refined, sensors)

    subprocess.run(overlay_cmd, shell=True, cwd=out, check=True)  # in place, the replaced files backed up
    assert {rel for rel, digest in snapshot(truth.root).items() if before.get(rel) != digest} == KITTI360_FILES
    assert_same_poses(convert_kitti360(truth.root, tmp_path / "from-overlay").pose_set("original"), refined, sensors)
    subprocess.run(overlay_cmd, shell=True, cwd=out, check=True)  # a second run keeps the backup of the originals
    subprocess.run(undo_cmd, shell=True, cwd=out, check=True)
    assert snapshot(truth.root) == before


# --- nuScenes ----------------------------------------------------------------------------------------------------

def convert_nuscenes(root: Path, out: Path, name: str = "scene-0061"):
    from drivepose_adapters.nuscenes import Config, NuScenesAdapter

    return open_scene(NuScenesAdapter(Config(subsequence_length_m=1.0)).convert(root, name, out, NullProgress()))


@pytest.fixture
def nuscenes(tmp_path):
    truth = fx_nuscenes.make_nuscenes(tmp_path / "nuscenes")
    scene = convert_nuscenes(truth.root, tmp_path / "scene")
    scene.write_pose_set(perturbed(scene.pose_set("original"), "refined", seed=5))
    return truth, scene, snapshot(truth.root)


def test_nuscenes_writes_the_two_tables_and_a_readme_and_overlays(nuscenes, tmp_path):
    truth, scene, before = nuscenes
    out = tmp_path / "out"
    export_scene(scene, "refined", "nuscenes", out, NullProgress())
    assert regular_files(out) == NUSCENES_FILES | {README} and not links(out)
    assert snapshot(truth.root) == before
    text = (out / README).read_text()
    assert str(truth.root.resolve()) in text and f"`{fx_nuscenes.VERSION}/`" in text and "do not overlay" not in text
    assert "shared by every scene of its log" in text
    merged = tmp_path / "merged"
    shutil.copytree(truth.root, merged)
    overlay(out, merged)
    assert {rel for rel, digest in snapshot(merged).items() if before.get(rel) != digest} <= NUSCENES_FILES
    again = convert_nuscenes(merged, tmp_path / "again").pose_set("original")
    assert_same_poses(again, scene.pose_set("refined"), ("CAM_FRONT", "CAM_BACK", "LIDAR_TOP"))
    # the full tables: every record of the dataset is still there
    for rel in NUSCENES_FILES:
        tokens = {r["token"] for r in json.loads((truth.root / rel).read_text())}
        assert {r["token"] for r in json.loads((merged / rel).read_text())} == tokens


def test_nuscenes_exports_of_two_scenes_accumulate_through_export_source(nuscenes, tmp_path):
    truth, first, before = nuscenes
    export_scene(first, "refined", "nuscenes", tmp_path / "first", NullProgress())
    second = convert_nuscenes(truth.root, tmp_path / "scene-0103", "scene-0103")
    second.write_pose_set(perturbed(second.pose_set("original"), "refined", seed=8))
    options = ExportOptions(adapter_overrides=[f"export_source={tmp_path / 'first'}"])
    export_scene(second, "refined", "nuscenes", tmp_path / "both", NullProgress(), options)
    assert str(truth.root.resolve()) in (tmp_path / "both" / README).read_text()  # the overlay target
    merged = tmp_path / "merged"
    shutil.copytree(truth.root, merged)
    overlay(tmp_path / "both", merged)
    for scene in (first, second):
        again = convert_nuscenes(merged, tmp_path / f"again-{scene.name}", scene.name).pose_set("original")
        expected = scene.pose_set("refined")
        np.testing.assert_allclose(again.trajectory.T_world_from_x, expected.trajectory.T_world_from_x, atol=1e-9)
    # one log: the calibrated_sensor records are shared, the last export's extrinsics hold
    assert_same_poses(again, second.pose_set("refined"), ("CAM_FRONT", "CAM_BACK", "LIDAR_TOP"))
    assert snapshot(truth.root) == before


def test_nuscenes_partial_tables_are_flagged_in_the_readme(nuscenes, tmp_path):
    _, scene, _ = nuscenes
    options = ExportOptions(adapter_overrides=[f"export_source={tmp_path / 'nowhere'}"])
    export_scene(scene, "refined", "nuscenes", tmp_path / "out", NullProgress(), options)
    text = (tmp_path / "out" / README).read_text()
    for rel in NUSCENES_FILES:
        assert f"**{rel}** holds only this scene's records" in text
    assert "do not overlay it" in text and str(tmp_path / "nowhere") in text
    assert regular_files(tmp_path / "out") == NUSCENES_FILES | {README}


# --- PandaSet and Waymo: changed files, symlinks to the rest (no copies), the README ------------------------------

def test_pandaset_export_copies_nothing_and_converts_with_its_readme(tmp_path):
    pytest.importorskip("pandas")
    import fixtures_pandaset as fx

    from drivepose_adapters.pandaset import Config, PandaSetAdapter

    truth = fx.make_pandaset(tmp_path / "pandaset")
    adapter = PandaSetAdapter(Config(subsequence_length_m=1.0))
    scene = open_scene(adapter.convert(truth.root, "001", tmp_path / "scene", NullProgress()))
    scene.write_pose_set(perturbed(scene.pose_set("original"), "refined", seed=6, keep_reference=True))
    before = snapshot(truth.root)
    changed = {"001/lidar/poses.json", *(f"001/camera/{cam}/poses.json" for cam in scene.cameras())}
    export_scene(scene, "refined", "pandaset", tmp_path / "linked", NullProgress())
    assert regular_files(tmp_path / "linked") == changed | {README} and links(tmp_path / "linked")
    again = open_scene(adapter.convert(tmp_path / "linked", "001", tmp_path / "again", NullProgress()))
    assert_same_poses(again.pose_set("original"), scene.pose_set("refined"), scene.cameras())
    options = ExportOptions(adapter_overrides=["export_link_unchanged=false"])
    export_scene(scene, "refined", "pandaset", tmp_path / "bare", NullProgress(), options)
    assert snapshot(tmp_path / "bare").keys() == changed | {README}
    assert str(truth.root.resolve()) in (tmp_path / "bare" / README).read_text()
    assert snapshot(truth.root) == before


def test_waymo_export_writes_the_changed_tables_and_converts_with_its_readme(tmp_path):
    pytest.importorskip("pyarrow")
    import fixtures_waymo as fx

    from drivepose_adapters.waymo import Config, WaymoAdapter

    truth = fx.make_waymo(tmp_path / "waymo")
    scene = open_scene(WaymoAdapter(Config()).convert(truth.root, fx.CONTEXT, tmp_path / "scene", NullProgress()))
    scene.write_pose_set(perturbed(scene.pose_set("original"), "refined", seed=7, keep_reference=True))
    before = snapshot(truth.root)
    # the trajectory holds the images' own vehicle poses: camera_image is rewritten too
    changed = {f"{tag}/{fx.CONTEXT}.parquet" for tag in ("vehicle_pose", "camera_calibration", "camera_image")}
    export_scene(scene, "refined", "waymo", tmp_path / "linked", NullProgress())
    assert regular_files(tmp_path / "linked") == changed | {README} and links(tmp_path / "linked")
    offset_ms = scene.metadata["waymo"]["vehicle_pose_time_offset"]["ms"]
    assert f"--vehicle-pose-time-offset-ms {offset_ms:g}" in (tmp_path / "linked" / README).read_text()
    adapter = WaymoAdapter(Config(vehicle_pose_time_offset_ms=offset_ms))
    again = open_scene(adapter.convert(tmp_path / "linked", fx.CONTEXT, tmp_path / "again", NullProgress()))
    assert_same_poses(again.pose_set("original"), scene.pose_set("refined"), scene.cameras())
    options = ExportOptions(adapter_overrides=["export_link_unchanged=false"])
    export_scene(scene, "refined", "waymo", tmp_path / "bare", NullProgress(), options)
    assert snapshot(tmp_path / "bare").keys() == changed | {README}
    assert str(truth.component_dir.resolve()) in (tmp_path / "bare" / README).read_text()
    assert snapshot(truth.root) == before


def test_kitti360_fisheye_of_the_scene_is_written_without_rectification():
    from types import SimpleNamespace

    from drivepose_adapters.kitti360.export import _cam_to_pose

    rng = np.random.default_rng(9)
    ext = {cam: se3.random_perturbation(rng, 5.0, 1.0) for cam in ("image_00", "image_02", "velodyne")}
    pose_set = PoseSet("refined", "velodyne", ext, Trajectory(np.array([0]), np.eye(4)[None]))
    R_rect = {"image_00": se3.make(se3.random_perturbation(rng, 1.0, 0.0)[:3, :3], np.zeros(3))}
    dataset = {cam: se3.random_perturbation(rng, 5.0, 1.0) for cam in ("image_00", "image_01", "image_02", "image_03")}
    written = _cam_to_pose(SimpleNamespace(sensors=ext), pose_set, dataset, R_rect)
    np.testing.assert_allclose(written["image_00"], ext["image_00"] @ R_rect["image_00"], atol=1e-12)
    np.testing.assert_allclose(written["image_02"], ext["image_02"], atol=1e-12)  # camToPose is the camera itself
    for cam in ("image_01", "image_03"):  # not in the scene: the dataset's values
        np.testing.assert_array_equal(written[cam], dataset[cam])
