"""Bad-input corpus: each damaged input ends in one error line naming the file and the fix.

Every case damages a private copy of a tiny input: the scene of `drivepose.testing.minimal_scene`, or a dataset
made by the builders of the adapter tests (`tests/adapters/fixtures_*.py`). It then runs the CLI in process and
checks four things. The exit code is 1. stderr is exactly one line, `error: ... ; fix: ...`, and that line names the
damaged file (or the option). No traceback appears. The command's output is absent afterwards, and so are the
output's temporary siblings (`.NAME.*`): `--out` of convert/export, optimize's pose set, evaluate's results.
A full disk is simulated by making the atomic writer (`drivepose.atomic.write_bytes`) raise `OSError(ENOSPC)`.
"""
from __future__ import annotations

import errno
import gzip
import importlib.util
import io
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from drivepose.cli.main import main
from drivepose.testing import minimal_scene

ADAPTER_TESTS = Path(__file__).resolve().parent / "adapters"
DATASET_SCENE = {"kitti360": "0000", "nuscenes": "scene-0061", "pandaset": "001",
                 "waymo": "10023947602400723454_1120_000_1140_000"}
DATASET_NEEDS = {"pandaset": "pandas", "waymo": "pyarrow"}

# A tiny optimizer and metrics registered through DRIVEPOSE_PLUGINS, so that optimize and evaluate run without
# optional dependencies; the metrics read every image or every scan, so damaged frames reach them.
LOCAL_PLUGINS = '''
from dataclasses import dataclass

import numpy as np

from drivepose.plugin_api import MetricValue, OptimizerResult


@dataclass
class NoOptions:
    pass


class Identity:
    """Returns the init poses unchanged."""
    name = "corpus_identity"
    Config = NoOptions

    def __init__(self, config):
        self.config = config

    def run(self, scene, init, subsequences, workdir, progress):
        return OptimizerResult(init.copy(), {})


class MeanBrightness:
    """Mean pixel value of every camera image."""
    name = "corpus_brightness"
    unit = ""
    higher_is_better = True
    needs = ("camera",)
    Config = NoOptions

    def __init__(self, config):
        self.config = config

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        values = [scene.load_image(c, f.index).mean() for c in scene.cameras() for f in scene.frames(c)]
        return MetricValue(float(np.mean(values)), "")


class MeanRange:
    """Mean LiDAR range of every scan."""
    name = "corpus_range"
    unit = "m"
    higher_is_better = False
    needs = ("lidar",)
    Config = NoOptions

    def __init__(self, config):
        self.config = config

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        ranges = [np.linalg.norm(scene.load_points(s, f.index)[:, :3], axis=1).mean()
                  for s in scene.lidars() for f in scene.frames(s)]
        return MetricValue(float(np.mean(ranges)), "m")
'''
PLUGIN_ENTRIES = ("optimizer:corpus_identity=dp_corpus_plugins:Identity;"
                  "metric:corpus_brightness=dp_corpus_plugins:MeanBrightness;"
                  "metric:corpus_range=dp_corpus_plugins:MeanRange")


@dataclass(frozen=True)
class Run:
    """A command line, the path (or option) its error line must name, and the output that must not appear."""

    argv: list[str]
    names: Path | str
    out: Path | None = None


class Inputs:
    """Private copies of the tiny inputs for one case (the masters are built once per module)."""

    def __init__(self, masters: dict[str, Path], build: Callable[[str], Path], tmp: Path, monkeypatch):
        self._masters, self._build, self.tmp, self.monkeypatch = masters, build, tmp, monkeypatch

    def scene(self) -> Path:
        return self._copy("scene")

    def dataset(self, kind: str) -> Path:
        if kind in DATASET_NEEDS:
            pytest.importorskip(DATASET_NEEDS[kind])
        return self._copy(kind)

    def _copy(self, kind: str) -> Path:
        if kind not in self._masters:
            self._masters[kind] = self._build(kind)
        target = self.tmp / kind
        shutil.copytree(self._masters[kind], target, symlinks=True)
        return target

    def convert(self, kind: str, root: Path, *options: str) -> list[str]:
        return ["convert", kind, str(root), "--scene", DATASET_SCENE[kind], "--out", str(self.out()), *options]

    def out(self) -> Path:
        return self.tmp / "out" / "result"

    def disk_full(self, when: Callable[[Path], bool], code: int = errno.ENOSPC) -> None:
        """Every atomic write whose target satisfies `when` fails as a full disk (or `code`) would."""
        import drivepose.atomic as atomic

        original = atomic.write_bytes

        def write_bytes(target, data):
            if when(Path(target)):
                raise OSError(code, os.strerror(code))
            return original(target, data)

        self.monkeypatch.setattr(atomic, "write_bytes", write_bytes)


CASES: dict[str, tuple[Callable[[Inputs], Run], str]] = {}
KNOWN_GAPS: dict[str, str] = {}  # case -> the product change it waits for (the case runs as an expected failure)


def case(message: str, known_gap: str | None = None):
    """Register a case: `damage(inputs) -> Run`; `message` is a fragment of the expected error line."""
    def register(damage: Callable[[Inputs], Run]) -> Callable[[Inputs], Run]:
        CASES[damage.__name__] = (damage, message)
        if known_gap:
            KNOWN_GAPS[damage.__name__] = known_gap
        return damage
    return register


# --- helpers that damage files ---------------------------------------------------------------------------------
def truncate(path: Path, keep: float | int = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: keep if isinstance(keep, int) else int(len(data) * keep)])


def edit_npz(path: Path, **changes: np.ndarray) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def edit_json(path: Path, change: Callable[[object], object]) -> None:
    """Rewrite a JSON file after `change` modified its data in place."""
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def trajectory(scene: Path, pose_set: str = "original") -> tuple[Path, np.ndarray, np.ndarray]:
    path = scene / "pose_sets" / pose_set / "trajectory.npz"
    with np.load(path) as z:
        return path, z["timestamps_ns"].copy(), z["T_world_from_rig"].copy()


def save_image(path: Path, width: int, height: int, fmt: str | None = None) -> None:
    from PIL import Image

    Image.fromarray(np.full((height, width, 3), 128, np.uint8)).save(path, format=fmt)


def optimize(scene: Path, *options: str) -> Run:
    return Run(["optimize", str(scene), "--method", "corpus_identity", *options], scene,
               scene / "pose_sets" / "corpus_identity")


def evaluate(scene: Path, metric: str, names: Path, *options: str) -> Run:
    return Run(["evaluate", str(scene), "--poses", "original", "--metrics", metric, *options], names,
               scene / "results" / metric)


def info(scene: Path, names: Path | str) -> Run:
    return Run(["info", str(scene)], names)


# --- poses -------------------------------------------------------------------------------------------------------
@case("pose 2 is not finite")
def nan_rig_pose(i: Inputs) -> Run:
    s = i.scene()
    path, _, T = trajectory(s)
    T[2, 0, 3] = np.nan
    edit_npz(path, T_world_from_rig=T)
    return info(s, path)


@case("is not finite")
def infinite_extrinsic(i: Inputs) -> Run:
    s = i.scene()
    path = s / "pose_sets" / "original" / "pose_set.json"
    edit_json(path, lambda d: d["T_rig_from_sensor"]["cam_front"][0].__setitem__(3, float("inf")))
    return Run(["compare", str(s), "--poses", "original"], path)


@case("pose 1 is not finite")
def nan_per_frame_pose(i: Inputs) -> Run:
    s = i.scene()
    t = np.load(s / "sensors" / "cam_front" / "timestamps_ns.npy")
    T = np.repeat(np.eye(4)[None], len(t), axis=0)
    T[1, 1, 3] = np.nan
    path = s / "pose_sets" / "original" / "sensor_trajectories.npz"
    np.savez(path, **{"cam_front.timestamps_ns": t, "cam_front.T_world_from_sensor": T})
    return info(s, path)


@case("is not a rigid transform")
def non_rigid_extrinsic(i: Inputs) -> Run:
    s = i.scene()
    path = s / "pose_sets" / "original" / "pose_set.json"
    edit_json(path, lambda d: d["T_rig_from_sensor"]["cam_front"][0].__setitem__(0, 2.0))
    return optimize(s)


@case("the trajectory has no poses")
def empty_pose_set(i: Inputs) -> Run:
    s = i.scene()
    path, _, _ = trajectory(s, "ground_truth")
    edit_npz(path, timestamps_ns=np.zeros(0, np.int64), T_world_from_rig=np.zeros((0, 4, 4)))
    return Run(["compare", str(s), "--poses", "original"], path)


@case("expected 6 4x4 poses")
def fewer_poses_than_timestamps(i: Inputs) -> Run:
    s = i.scene()
    path, _, T = trajectory(s)
    edit_npz(path, T_world_from_rig=T[:-1])
    return info(s, path)


@case("expected a 4x4 matrix")
def extrinsic_not_4x4(i: Inputs) -> Run:
    s = i.scene()
    path = s / "pose_sets" / "original" / "pose_set.json"
    edit_json(path, lambda d: d["T_rig_from_sensor"].__setitem__("cam_front", [[1.0, 0.0], [0.0, 1.0]]))
    return info(s, path)


@case("extrinsics for unknown sensors ['radar']")
def extrinsic_of_unknown_sensor(i: Inputs) -> Run:
    s = i.scene()
    path = s / "pose_sets" / "original" / "pose_set.json"
    edit_json(path, lambda d: d["T_rig_from_sensor"].__setitem__("radar", np.eye(4).tolist()))
    return Run(["export", str(s), "--format", "tum", "--out", str(i.out())], path, i.out())


@case("no extrinsic for sensors ['cam_front']")
def missing_extrinsic(i: Inputs) -> Run:
    s = i.scene()
    path = s / "pose_sets" / "original" / "pose_set.json"
    edit_json(path, lambda d: d["T_rig_from_sensor"].pop("cam_front"))
    return info(s, path)


@case("missing field 'reference_sensor'")
def pose_set_without_reference_sensor(i: Inputs) -> Run:
    s = i.scene()
    path = s / "pose_sets" / "original" / "pose_set.json"
    edit_json(path, lambda d: d.pop("reference_sensor"))
    return info(s, path)


@case("corrupt array file")
def truncated_trajectory_npz(i: Inputs) -> Run:
    s = i.scene()
    path, _, _ = trajectory(s)
    truncate(path)
    return Run(["export", str(s), "--format", "tum", "--out", str(i.out())], path, i.out())


# --- timestamps ----------------------------------------------------------------------------------------------------
@case("timestamps are not strictly increasing at index 2")
def unsorted_trajectory_timestamps(i: Inputs) -> Run:
    s = i.scene()
    path, t, _ = trajectory(s)
    t[[1, 2]] = t[[2, 1]]
    edit_npz(path, timestamps_ns=t)
    return optimize(s)


@case("timestamps are not strictly increasing at index 3")
def duplicate_frame_timestamps(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "cam_front" / "timestamps_ns.npy"
    t = np.load(path)
    t[3] = t[2]
    np.save(path, t)
    return info(s, path)


@case("timestamps must be a 1-D integer array of ns")
def float_timestamps(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "lidar_top" / "timestamps_ns.npy"
    np.save(path, np.load(path).astype(np.float64))
    return info(s, path)


# --- sensors and frames ------------------------------------------------------------------------------------------
@case("file is missing")
def missing_sensor_folder(i: Inputs) -> Run:
    s = i.scene()
    shutil.rmtree(s / "sensors" / "cam_front")
    return info(s, s / "sensors" / "cam_front")


@case("frame file is missing (1 of 6 missing)")
def missing_frame_file(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "lidar_top" / "data" / "000003.npy"
    path.unlink()
    return Run(["export", str(s), "--format", "tum", "--out", str(i.out())], path, i.out())


@case("mask file is missing")
def missing_masks(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d["sensors"]["cam_front"].__setitem__("has_masks", True))
    return info(s, s / "sensors" / "cam_front" / "masks" / "000000.png")


@case("image is 40x30, the sensor says 32x24")
def image_of_the_wrong_size(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "cam_front" / "data" / "000002.png"
    save_image(path, 40, 30)
    return evaluate(s, "corpus_brightness", path)


@case("corrupt image")
def truncated_png(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "cam_front" / "data" / "000004.png"
    truncate(path, 20)
    return evaluate(s, "corpus_brightness", path)


@case("scan has shape (5, 2) float32, expected (N, 3) float32")
def scan_of_the_wrong_shape(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "lidar_top" / "data" / "000001.npy"
    np.save(path, np.zeros((5, 2), np.float32))
    return evaluate(s, "corpus_range", path)


@case("corrupt array file")
def truncated_npy_scan(i: Inputs) -> Run:
    s = i.scene()
    path = s / "sensors" / "lidar_top" / "data" / "000005.npy"
    truncate(path, 0.3)
    return evaluate(s, "corpus_range", path)


@case("K must be a finite 3x3 matrix")
def camera_with_nan_intrinsics(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d["sensors"]["cam_front"]["K"][0].__setitem__(0, float("nan")))
    return info(s, s / "scene.json")


@case("invalid sensor description")
def camera_without_intrinsics(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d["sensors"]["cam_front"].pop("K"))
    return info(s, f"{s / 'scene.json'}: sensors.cam_front")


@case("expected an object {sensor name: description}, got list")
def sensors_not_an_object(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d.__setitem__("sensors", []))
    return info(s, s / "scene.json")


@case("reference sensor 'radar' is not a sensor")
def unknown_reference_sensor(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d.__setitem__("reference_sensor", "radar"))
    return info(s, s / "scene.json")


# --- subsequences --------------------------------------------------------------------------------------------------
def _zero_length(d: list) -> None:
    d[0].update(end_ns=d[0]["start_ns"], last_index=d[0]["first_index"], length_m=0.0)


@case("subsequence '0000' is empty or reversed")
def zero_length_subsequence(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "subsequences.json", _zero_length)
    return optimize(s, "--subsequences", "0000")


@case("subsequence '0001' is empty or reversed")
def reversed_subsequence(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "subsequences.json", lambda d: d[1].update(start_ns=d[1]["end_ns"], end_ns=d[1]["start_ns"]))
    return evaluate(s, "corpus_range", s / "subsequences.json")


@case("subsequence id '0000' appears twice")
def duplicate_subsequence_id(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "subsequences.json", lambda d: d[1].__setitem__("id", "0000"))
    return info(s, s / "subsequences.json")


@case("invalid subsequence (KeyError")
def subsequence_without_end(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "subsequences.json", lambda d: d[0].pop("end_ns"))
    return info(s, s / "subsequences.json")


# --- scene files and versions --------------------------------------------------------------------------------------
@case("unknown format version 2 (this drivepose reads 1)")
def newer_format_version(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d.__setitem__("format_version", 2))
    return info(s, s / "scene.json")


@case("not a drivepose scene")
def not_a_drivepose_scene(i: Inputs) -> Run:
    s = i.scene()
    edit_json(s / "scene.json", lambda d: d.__setitem__("format", "nerfstudio"))
    return info(s, s / "scene.json")


@case("corrupt JSON")
def truncated_scene_json(i: Inputs) -> Run:
    s = i.scene()
    truncate(s / "scene.json", 60)
    return optimize(s)


@case("corrupt array file")
def truncated_boxes(i: Inputs) -> Run:
    s = i.scene()
    (s / "boxes.npz").write_bytes(b"PK\x03\x04" + bytes(20))
    return info(s, s / "boxes.npz")


@case("scene directory does not exist")
def scene_directory_missing(i: Inputs) -> Run:
    return info(i.tmp / "no-such-scene", i.tmp / "no-such-scene")


@case("SCENE is a file, not a scene directory")
def scene_given_as_a_file(i: Inputs) -> Run:
    s = i.scene()
    return optimize(s / "scene.json")


# --- a full disk, a read-only folder -------------------------------------------------------------------------------
@case("cannot write pose set 'corpus_identity': No space left on device")
def disk_full_writing_a_pose_set(i: Inputs) -> Run:
    s = i.scene()
    i.disk_full(lambda target: "pose_sets" in target.parts)
    run = optimize(s)
    return Run(run.argv, s / "pose_sets" / "corpus_identity", run.out)


@case("cannot write the scene: No space left on device")
def disk_full_at_the_last_file_of_a_conversion(i: Inputs) -> Run:
    root = i.dataset("kitti360")
    i.disk_full(lambda target: target.name == "scene.json")
    return Run(i.convert("kitti360", root), i.out(), i.out())


@case("cannot write the scene: Read-only file system")
def read_only_output_folder(i: Inputs) -> Run:
    root = i.dataset("nuscenes")
    i.disk_full(lambda target: True, errno.EROFS)
    return Run(i.convert("nuscenes", root), i.out(), i.out())


STORAGE_GAP = ("an OSError(ENOSPC) from drivepose.atomic outside the scene writer and the pose-set writer reaches "
               "the CLI as an unexpected error: {} needs drivepose.format.v1.write_failure (or the CLI a handler "
               "for storage errnos)")


@case("No space left on device", STORAGE_GAP.format("drivepose/optimization.py (runs/NAME/config.yaml)"))
def disk_full_writing_the_run_config(i: Inputs) -> Run:
    s = i.scene()
    i.disk_full(lambda target: "runs" in target.parts)
    run = optimize(s)
    return Run(run.argv, s / "runs" / "corpus_identity", run.out)


@case("No space left on device", STORAGE_GAP.format("drivepose/evaluation/runner.py (results/)"))
def disk_full_writing_a_result(i: Inputs) -> Run:
    s = i.scene()
    i.disk_full(lambda target: "results" in target.parts)
    return evaluate(s, "corpus_range", s / "results" / "corpus_range")


@case("No space left on device", STORAGE_GAP.format("drivepose/export/"))
def disk_full_exporting(i: Inputs) -> Run:
    s = i.scene()
    i.disk_full(lambda target: True)
    return Run(["export", str(s), "--format", "tum", "--out", str(i.out())], i.out(), i.out())


# --- KITTI-360 -----------------------------------------------------------------------------------------------------
KITTI_SEQ = "2013_05_28_drive_0000_sync"


@case("Velodyne scan is truncated: 115 bytes")
def kitti360_truncated_bin(i: Inputs) -> Run:
    root = i.dataset("kitti360")
    path = root / "data_3d_raw" / KITTI_SEQ / "velodyne_points" / "data" / "0000000006.bin"
    truncate(path, 115)
    return Run(i.convert("kitti360", root), path, i.out())


@case("6 of 6 image_01 images of posed frames are missing")
def kitti360_missing_camera_folder(i: Inputs) -> Run:
    root = i.dataset("kitti360")
    shutil.rmtree(root / "data_2d_raw" / KITTI_SEQ / "image_01")
    return Run(i.convert("kitti360", root), root / "data_2d_raw" / KITTI_SEQ / "image_01", i.out())


@case("image_00 image is 17x9 px, the calibration says 16x8")
def kitti360_image_of_the_wrong_size(i: Inputs) -> Run:
    root = i.dataset("kitti360")
    path = root / "data_2d_raw" / KITTI_SEQ / "image_00" / "data_rect" / "0000000004.png"
    save_image(path, 17, 9)
    return Run(i.convert("kitti360", root), path, i.out())


def _kitti_poses(root: Path, change: Callable[[list[str]], None]) -> Path:
    path = root / "data_poses" / KITTI_SEQ / "poses.txt"
    lines = path.read_text().splitlines()
    change(lines)
    path.write_text("\n".join(lines) + "\n")
    return path


@case("non-finite number 'nan'")
def kitti360_nan_pose(i: Inputs) -> Run:
    root = i.dataset("kitti360")

    def put_nan(lines: list[str]) -> None:
        fields = lines[1].split()
        fields[4] = "nan"
        lines[1] = " ".join(fields)
    return Run(i.convert("kitti360", root), f"{_kitti_poses(root, put_nan)}:2", i.out())


@case("frame ids are not increasing (4 then 3)")
def kitti360_unsorted_pose_lines(i: Inputs) -> Run:
    root = i.dataset("kitti360")

    def swap(lines: list[str]) -> None:
        lines[1], lines[2] = lines[2], lines[1]
    return Run(i.convert("kitti360", root), _kitti_poses(root, swap), i.out())


@case("timestamps of frames 3 and 4 are not increasing")
def kitti360_duplicate_timestamps(i: Inputs) -> Run:
    root = i.dataset("kitti360")
    path = root / "data_3d_raw" / KITTI_SEQ / "velodyne_points" / "timestamps.txt"
    lines = path.read_text().splitlines()
    lines[4] = lines[3]
    path.write_text("\n".join(lines) + "\n")
    return Run(i.convert("kitti360", root), path, i.out())


@case("frames '5:5' selects nothing")
def kitti360_zero_length_frame_range(i: Inputs) -> Run:
    root = i.dataset("kitti360")
    return Run(i.convert("kitti360", root, "--frames", "5:5"), "kitti360 config: frames", i.out())


# --- nuScenes ------------------------------------------------------------------------------------------------------
def _nuscenes_files(root: Path, channel: str) -> list[Path]:
    records = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    return sorted(root / r["filename"] for r in records if f"/{channel}/" in f"/{r['filename']}")


@case("LIDAR_TOP scan is truncated")
def nuscenes_truncated_pcd_bin(i: Inputs) -> Run:
    root = i.dataset("nuscenes")
    path = _nuscenes_files(root, "LIDAR_TOP")[0]
    truncate(path, path.stat().st_size - 6)
    return Run(i.convert("nuscenes", root), path, i.out())


@case("not a nuScenes dataroot for v1.0-trainval")
def nuscenes_wrong_dataset_version(i: Inputs) -> Run:
    root = i.dataset("nuscenes")
    return Run(i.convert("nuscenes", root, "--version", "v1.0-trainval"), root, i.out())


@case("has a non-finite pose or a zero quaternion")
def nuscenes_nan_ego_pose(i: Inputs) -> Run:
    root = i.dataset("nuscenes")
    path = root / "v1.0-mini" / "ego_pose.json"
    edit_json(path, lambda d: [e["translation"].__setitem__(0, float("nan")) for e in d])
    return Run(i.convert("nuscenes", root), path, i.out())


@case("CAM_FRONT has two sample_data at timestamp")
def nuscenes_duplicate_timestamps(i: Inputs) -> Run:
    root = i.dataset("nuscenes")
    path = root / "v1.0-mini" / "sample_data.json"
    scene_token = next(s["token"] for s in json.loads((root / "v1.0-mini" / "scene.json").read_text())
                       if s["name"] == DATASET_SCENE["nuscenes"])
    in_scene = {s["token"] for s in json.loads((root / "v1.0-mini" / "sample.json").read_text())
                if s["scene_token"] == scene_token}

    def duplicate(records: list) -> None:
        front = sorted((r for r in records if "/CAM_FRONT/" in r["filename"] and r["is_key_frame"]
                        and r["sample_token"] in in_scene), key=lambda r: r["timestamp"])
        front[1]["timestamp"] = front[0]["timestamp"]
    edit_json(path, duplicate)
    return Run(i.convert("nuscenes", root), path, i.out())


@case("CAM_FRONT files of scene scene-0061 are missing")
def nuscenes_missing_sensor_folder(i: Inputs) -> Run:
    root = i.dataset("nuscenes")
    shutil.rmtree(root / "samples" / "CAM_FRONT")
    return Run(i.convert("nuscenes", root), root / "samples" / "CAM_FRONT", i.out())


# --- PandaSet ------------------------------------------------------------------------------------------------------
@case("truncated or corrupt pickle")
def pandaset_truncated_pkl_gz(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    path = root / "001" / "lidar" / "02.pkl.gz"
    truncate(path)
    return Run(i.convert("pandaset", root), path, i.out())


@case("expected a pickled pandas DataFrame")
def pandaset_pickle_of_the_wrong_type(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    path = root / "001" / "lidar" / "01.pkl.gz"
    path.write_bytes(gzip.compress(b"\x80\x04K\x01."))  # the pickle of the integer 1
    return Run(i.convert("pandaset", root), path, i.out())


@case("no camera 'left_camera' in this dataset/scene")
def pandaset_missing_camera_folder(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    shutil.rmtree(root / "001" / "camera" / "left_camera")
    return Run(i.convert("pandaset", root, "--cameras", "front_camera,left_camera"), root / "001" / "camera",
               i.out())


@case("image is 7x5 px, the calibration says 16x12")
def pandaset_image_of_the_wrong_size(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    path = root / "001" / "camera" / "front_camera" / "01.jpg"
    save_image(path, 7, 5, "JPEG")
    return Run(i.convert("pandaset", root), path, i.out())


@case("not a valid pose")
def pandaset_nan_pose(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    path = root / "001" / "lidar" / "poses.json"
    edit_json(path, lambda d: d[1]["position"].__setitem__("x", float("nan")))
    return Run(i.convert("pandaset", root), path, i.out())


@case("timestamps are not strictly increasing at index 2")
def pandaset_unsorted_timestamps(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    path = root / "001" / "lidar" / "timestamps.json"
    edit_json(path, lambda d: d.__setitem__(slice(1, 3), [d[2], d[1]]))
    return Run(i.convert("pandaset", root), path, i.out())


@case("poses.json has 0 entries but timestamps.json has 4")
def pandaset_empty_pose_file(i: Inputs) -> Run:
    root = i.dataset("pandaset")
    (root / "001" / "lidar" / "poses.json").write_text("[]")
    return Run(i.convert("pandaset", root), root / "001" / "lidar", i.out())


# --- Waymo ---------------------------------------------------------------------------------------------------------
def _waymo_table(root: Path, tag: str) -> Path:
    return root / "training" / tag / f"{DATASET_SCENE['waymo']}.parquet"


def _rewrite_column(path: Path, column: str, change: Callable[[list], None]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    k = table.schema.get_field_index(column)
    values = table.column(column).to_pylist()
    change(values)
    pq.write_table(table.set_column(k, table.schema.field(k), pa.array(values, table.schema.field(k).type)), path)


@case("corrupt or truncated parquet file")
def waymo_truncated_parquet(i: Inputs) -> Run:
    root = i.dataset("waymo")
    path = _waymo_table(root, "lidar")
    truncate(path)
    return Run(i.convert("waymo", root), path, i.out())


@case("no frame of context")
def waymo_empty_vehicle_pose(i: Inputs) -> Run:
    import pyarrow.parquet as pq

    root = i.dataset("waymo")
    path = _waymo_table(root, "vehicle_pose")
    pq.write_table(pq.read_table(path).slice(0, 0), path)
    return Run(i.convert("waymo", root), path, i.out())


@case("pose 1 is not finite")
def waymo_nan_vehicle_pose(i: Inputs) -> Run:
    root = i.dataset("waymo")
    path = _waymo_table(root, "vehicle_pose")
    _rewrite_column(path, "[VehiclePoseComponent].world_from_vehicle.transform",
                    lambda v: v.__setitem__(1, [float("nan")] * 16))
    return Run(i.convert("waymo", root), path, i.out())


@case("appears twice")
def waymo_duplicate_frame(i: Inputs) -> Run:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = i.dataset("waymo")
    path = _waymo_table(root, "vehicle_pose")
    table = pq.read_table(path)
    pq.write_table(pa.concat_tables([table, table.slice(0, 1)]), path)
    return Run(i.convert("waymo", root), path, i.out())


@case("image is 7x5 px, the calibration says 16x12")
def waymo_image_of_the_wrong_size(i: Inputs) -> Run:
    from PIL import Image

    root = i.dataset("waymo")
    path = _waymo_table(root, "camera_image")
    jpeg = io.BytesIO()
    Image.fromarray(np.zeros((5, 7, 3), np.uint8)).save(jpeg, format="JPEG")
    _rewrite_column(path, "[CameraImageComponent].image", lambda v: v.__setitem__(0, jpeg.getvalue()))
    return Run(i.convert("waymo", root), path, i.out())


# --- the test --------------------------------------------------------------------------------------------------------
def _load_builder(kind: str):
    """`tests/adapters/fixtures_<kind>.py` (a plain folder, not a package), imported once."""
    name = f"fixtures_{kind}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ADAPTER_TESTS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="module")
def masters(tmp_path_factory):
    """Built on first use: the minimal scene and each adapter's tiny dataset, never modified."""
    base = tmp_path_factory.mktemp("bad_input_masters")

    def build(kind: str) -> Path:
        target = base / kind
        if kind == "scene":
            return minimal_scene(target)
        builder = _load_builder(kind)
        getattr(builder, f"make_{kind}")(target)
        return target

    return {}, build


@pytest.fixture
def local_plugins(tmp_path, monkeypatch):
    folder = tmp_path / "plugins"
    folder.mkdir()
    (folder / "dp_corpus_plugins.py").write_text(LOCAL_PLUGINS)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("DRIVEPOSE_PLUGINS", PLUGIN_ENTRIES)
    monkeypatch.setenv("DRIVEPOSE_PROGRESS", "never")
    monkeypatch.setenv("DRIVEPOSE_LOG_DIR", str(tmp_path / "logs"))
    yield
    sys.modules.pop("dp_corpus_plugins", None)


def test_the_corpus_holds_at_least_30_cases():
    assert len(set(CASES) - set(KNOWN_GAPS)) >= 30, sorted(CASES)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(reason=KNOWN_GAPS[n])) if n in KNOWN_GAPS
                                  else n for n in sorted(CASES)])
def test_bad_input_ends_in_one_line_naming_the_file_and_the_fix(name, masters, local_plugins, tmp_path, monkeypatch,
                                                                capsys):
    damage, message = CASES[name]
    store, build = masters
    run = damage(Inputs(store, build, tmp_path / "case", monkeypatch))
    capsys.readouterr()
    code = main(run.argv)
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 1, f"exit code {code}; stderr: {captured.err}"
    assert "Traceback" not in captured.err + captured.out
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    line = lines[0]
    assert message in line, line
    assert str(run.names) in line, f"the error does not name {run.names}: {line}"
    assert "; fix: " in line and line.split("; fix: ", 1)[1].strip(), f"no fix in: {line}"
    assert not (tmp_path / "logs").exists(), "an unexpected error wrote a traceback log"
    if run.out is not None:
        assert not run.out.exists(), f"partial output left at {run.out}"
        leftovers = [p.name for p in run.out.parent.glob(f".{run.out.name}.*")] if run.out.parent.exists() else []
        assert not leftovers, f"temporary output left next to {run.out}: {leftovers}"
