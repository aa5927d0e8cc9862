"""Reading (and writing back) PandaSet's own files: poses.json, timestamps.json, intrinsics.json, pickled DataFrames.

Layout (pandaset-devkit): `<root>/<seq>/{camera/<cam>/{NN.jpg, intrinsics.json, poses.json, timestamps.json},
lidar/{NN.pkl.gz, poses.json, timestamps.json}, annotations/cuboids/NN.pkl.gz, meta/{gps.json, timestamps.json}}`.
poses.json is a list of `{"position": {x, y, z}, "heading": {w, x, y, z}}`, the sensor's pose in the world
(T_world_from_sensor, quaternion w first); timestamps are float seconds. LiDAR points (`x, y, z, i, t, d`) and cuboids
are in the world frame. pandas is imported only where a DataFrame is read.
"""
from __future__ import annotations

import json
import pickle
import zlib
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np

from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.model import Boxes

from ..common import seconds_to_ns

CAMERA_NAMES = ("front_camera", "front_left_camera", "front_right_camera", "left_camera", "right_camera",
                "back_camera")
LIDAR = "lidar"
# The PandaSet sequences of the paper (each used whole).
PAPER_SEQUENCES = ("001", "002", "003", "005", "011", "013", "015", "016", "017", "019")
LIDAR_COLUMNS = ("x", "y", "z", "i", "t", "d")
CUBOID_COLUMNS = ("uuid", "label", "yaw", "stationary", "position.x", "position.y", "position.z", "dimensions.x",
                  "dimensions.y", "dimensions.z", "cuboids.sibling_id", "cuboids.sensor_id")
DEVICES = {0: "Pandar64 (mechanical 360°)", 1: "PandarGT (front-facing)"}
_FIX_DOWNLOAD = "re-download or re-extract this sequence"


def is_sequence_dir(path: Path) -> bool:
    return (path / "lidar").is_dir() and (path / "camera").is_dir()


def find_sequences(root: Path) -> list[str]:
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and is_sequence_dir(p))


def resolve_sequence(source: Path | None, scene: str | None) -> tuple[Path, str]:
    """(sequence folder, sequence name) from SOURCE (the PandaSet root, or one sequence folder) and --scene."""
    if source is None:
        raise DriveposeError("PandaSet needs SOURCE, the dataset root", "convert pandaset",
                             "e.g. drivepose convert pandaset /data/pandaset --scene 001 --out scene")
    source = Path(source)
    if not source.is_dir():
        raise DriveposeError("PandaSet root does not exist", str(source), "pass the folder holding 001/, 002/, ...")
    if is_sequence_dir(source) and (scene is None or scene == source.name):
        return source, source.name
    found = find_sequences(source)
    if not found:
        raise DriveposeError("not a PandaSet root: no sequence folder with camera/ and lidar/", str(source),
                             "pass the folder holding 001/, 002/, ... (or one sequence folder)")
    if scene is None:
        if len(found) == 1:
            return source / found[0], found[0]
        raise DriveposeError(f"{len(found)} sequences under the root; which one?", str(source),
                             f"pass --scene (one of {', '.join(found[:12])}{' ...' if len(found) > 12 else ''})")
    name = str(scene)
    if name not in found and name.isdigit() and f"{int(name):03d}" in found:
        name = f"{int(name):03d}"
    if name not in found:
        raise DriveposeError(f"no sequence {scene!r} under the PandaSet root", str(source),
                             f"use one of {', '.join(found[:12])}{' ...' if len(found) > 12 else ''}")
    return source / name, name


# --- JSON ----------------------------------------------------------------------------------------------------
def read_json(path: Path, expect: type) -> Any:
    if not path.is_file():
        raise DriveposeError("file is missing", str(path), _FIX_DOWNLOAD)
    try:
        data = json.loads(path.read_text(), parse_float=Decimal)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DriveposeError(f"corrupt JSON ({e})", str(path), _FIX_DOWNLOAD) from None
    if not isinstance(data, expect):
        raise DriveposeError(f"expected a JSON {'list' if expect is list else 'object'}, got {type(data).__name__}",
                             str(path), _FIX_DOWNLOAD)
    return data


def _number(d: Any, key: str, where: str) -> float:
    if not isinstance(d, dict) or key not in d:
        raise DriveposeError(f"missing field {key!r}", where, _FIX_DOWNLOAD)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, Decimal)):
        raise DriveposeError(f"field {key!r} is not a number ({v!r})", where, _FIX_DOWNLOAD)
    return float(v)


def read_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) T_world_from_sensor from a poses.json list of {position: {x,y,z}, heading: {w,x,y,z}}."""
    data = read_json(path, list)
    quats, positions = np.zeros((len(data), 4)), np.zeros((len(data), 3))
    for i, entry in enumerate(data):
        where = f"{path}: [{i}]"
        if not isinstance(entry, dict):
            raise DriveposeError("pose entry is not an object", where, _FIX_DOWNLOAD)
        for k, key in enumerate("xyz"):
            positions[i, k] = _number(entry.get("position"), key, f"{where}.position")
        for k, key in enumerate("wxyz"):
            quats[i, k] = _number(entry.get("heading"), key, f"{where}.heading")
        norm = np.linalg.norm(quats[i])
        if not np.isfinite(positions[i]).all() or not abs(norm - 1.0) < 1e-3:
            raise DriveposeError(f"not a valid pose (quaternion norm {norm:.6g}, position {positions[i].tolist()})",
                                 where, _FIX_DOWNLOAD)
    if len(data) == 0:
        return np.zeros((0, 4, 4))
    return se3.from_quat_wxyz(quats / np.linalg.norm(quats, axis=1, keepdims=True), positions)


def poses_entries(T: np.ndarray) -> list[dict]:
    """poses.json entries for T_world_from_sensor (N, 4, 4), in PandaSet's own structure (quaternion w first)."""
    q = se3.to_quat_wxyz(T)
    return [{"position": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
             "heading": {"w": float(qi[0]), "x": float(qi[1]), "y": float(qi[2]), "z": float(qi[3])}}
            for t, qi in zip(np.asarray(T)[:, :3, 3], q)]


def updated_poses_json(path: Path, indices: np.ndarray, T: np.ndarray) -> str:
    """The text of the poses.json at `path` with entries `indices` replaced by T (others kept verbatim)."""
    entries = json.loads(path.read_text())
    for i, entry in zip(np.asarray(indices, dtype=np.int64), poses_entries(T)):
        entries[int(i)] = entry
    return json.dumps(entries)


def read_timestamps(path: Path) -> np.ndarray:
    data = read_json(path, list)
    return np.array([seconds_to_ns(v, f"{path}: [{i}]") for i, v in enumerate(data)], dtype=np.int64)


def read_intrinsics(path: Path) -> np.ndarray:
    d = read_json(path, dict)
    fx, fy, cx, cy = (_number(d, k, str(path)) for k in ("fx", "fy", "cx", "cy"))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# --- frame files ---------------------------------------------------------------------------------------------
def frame_files(folder: Path, suffixes: tuple[str, ...], what: str) -> list[Path]:
    """The numbered frame files (`00.jpg`, `01.pkl.gz` ...) of a folder, in frame order."""
    if not folder.is_dir():
        raise DriveposeError(f"{what} folder is missing", str(folder), _FIX_DOWNLOAD)
    files = {}
    for p in folder.iterdir():
        for suffix in suffixes:
            if p.name.endswith(suffix) and p.name[: -len(suffix)].isdigit():
                files.setdefault(int(p.name[: -len(suffix)]), p)  # .pkl.gz wins over .pkl (first suffix)
    indices = sorted(files)
    if indices != list(range(len(indices))):
        missing = sorted(set(range(max(indices, default=-1) + 1)) - set(indices))
        raise DriveposeError(f"{what} frame {missing[0]:02d} is missing", str(folder), _FIX_DOWNLOAD)
    return [files[i] for i in indices]


def read_dataframe(path: Path, columns: tuple[str, ...]):
    """A pickled pandas DataFrame (`.pkl.gz` or `.pkl`) with at least `columns`."""
    import pandas as pd

    if not path.is_file():
        raise DriveposeError("file is missing", str(path), _FIX_DOWNLOAD)
    try:
        df = pd.read_pickle(path)
    except (EOFError, OSError, pickle.UnpicklingError, zlib.error, ValueError, IndexError, KeyError) as e:
        raise DriveposeError(f"truncated or corrupt pickle ({type(e).__name__}: {e})", str(path),
                             _FIX_DOWNLOAD) from None
    except (ImportError, AttributeError, TypeError) as e:
        raise DriveposeError(f"cannot unpickle with pandas {pd.__version__} ({type(e).__name__}: {e})", str(path),
                             "try another pandas version (the files were pickled with an old pandas)") from None
    if not isinstance(df, pd.DataFrame):
        raise DriveposeError(f"expected a pickled pandas DataFrame, got {type(df).__name__}", str(path), _FIX_DOWNLOAD)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DriveposeError(f"DataFrame lacks column {missing[0]!r} (has {list(df.columns)})", str(path),
                             _FIX_DOWNLOAD)
    return df


def read_scan(path: Path, device: int | None) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float64 and (N, 3) [intensity, time s (float64), device] of one LiDAR frame."""
    df = read_dataframe(path, LIDAR_COLUMNS)
    xyz = df[["x", "y", "z"]].to_numpy(dtype=np.float64)
    extra = df[["i", "t", "d"]].to_numpy(dtype=np.float64)
    keep = np.isfinite(xyz).all(axis=1) & np.isfinite(extra).all(axis=1)
    if device is not None:
        keep &= extra[:, 2] == device
    return xyz[keep], extra[keep]


# --- cuboids -------------------------------------------------------------------------------------------------
def _is_none(v: Any) -> bool:
    return v is None or (isinstance(v, float) and np.isnan(v)) or (isinstance(v, str) and v.strip() in ("", "-"))


def build_boxes(frames: list[tuple[int, Any]]) -> tuple[Boxes, dict[str, Any]]:
    """`Boxes` (world frame) from per-frame cuboid DataFrames [(timestamp_ns, df)], siblings de-duplicated.

    Moving objects seen by both LiDARs have two cuboids (`cuboids.sensor_id` 0 and 1) linked by
    `cuboids.sibling_id`. Linked uuids become one instance; per frame it keeps one cuboid: the one of the longer
    track, then the one of the 360° LiDAR (sensor 0). An instance moves if any of its cuboids is not `stationary`.
    Box frame: centre `position.*`, rotation R_z(yaw), extents `dimensions.x/y/z` along its x/y/z axes (the corner
    formula of the devkit's `center_box_to_corners`).
    """
    rows = []
    for frame, (t_ns, df) in enumerate(frames):
        for r in df[list(CUBOID_COLUMNS)].itertuples(index=False, name=None):
            rows.append((frame, t_ns, *r))
    info = {"cuboids": len(rows), "duplicates_removed": 0, "instances": 0, "moving_instances": 0}
    if not rows:
        return Boxes.empty(), info
    uuids = sorted({str(r[2]) for r in rows})
    parent = {u: u for u in uuids}

    def find(u: str) -> str:
        while parent[u] != u:
            parent[u] = parent[parent[u]]
            u = parent[u]
        return u

    for r in rows:
        sib = r[12]
        if not _is_none(sib) and str(sib) in parent:
            a, b = find(str(r[2])), find(str(sib))
            if a != b:
                parent[max(a, b)] = min(a, b)
    track_length: dict[str, int] = {}
    for u in {(str(r[2]), r[0]) for r in rows}:
        track_length[u[0]] = track_length.get(u[0], 0) + 1
    groups = sorted({find(u) for u in uuids})
    group_id = {g: i for i, g in enumerate(groups)}
    best: dict[tuple[str, int], tuple] = {}
    for r in rows:
        key = (find(str(r[2])), r[0])
        sensor = r[13]
        sensor = 0 if _is_none(sensor) else int(sensor)
        rank = (track_length[str(r[2])], -abs(sensor), str(r[2]))
        if key not in best or rank > best[key][0]:
            best[key] = (rank, r)
    moving_groups = {find(str(r[2])) for r in rows if not (r[5] is True or r[5] == True)}  # noqa: E712 (numpy bools)
    kept = [v[1] for k, v in sorted(best.items(), key=lambda kv: (group_id[kv[0][0]], kv[0][1]))]
    n = len(kept)
    yaw = np.array([float(r[4]) for r in kept])
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1
    centre = np.array([[float(r[6]), float(r[7]), float(r[8])] for r in kept])
    size = np.array([[float(r[9]), float(r[10]), float(r[11])] for r in kept])
    groups_of = [find(str(r[2])) for r in kept]
    boxes = Boxes(np.array([r[1] for r in kept], dtype=np.int64), np.array([group_id[g] for g in groups_of], np.int64),
                  se3.make(R, centre), size, np.array([g in moving_groups for g in groups_of], bool),
                  np.array([str(r[3]) for r in kept], dtype=str))
    finite = np.isfinite(boxes.T_world_from_box).all(axis=(1, 2)) & np.isfinite(boxes.size_lwh).all(axis=1)
    if not finite.all():
        boxes = boxes.select(finite)
    info.update(duplicates_removed=len(rows) - n, instances=len(groups), moving_instances=len(moving_groups),
                non_finite_dropped=int((~finite).sum()))
    return boxes, info
