"""KITTI-360 on disk: paths and readers of the calibration, pose, timestamp and 3D box files.

Layout (the official folder tree; `{seq}` = `2013_05_28_drive_0000_sync`, frames `{frame:010d}`):
```
calibration/calib_cam_to_pose.txt     image_0k: 12 numbers = 3x4 camera (unrectified for 00/01) -> IMU/GPS "pose"
calibration/calib_cam_to_velo.txt     12 numbers = 3x4 unrectified image_00 -> Velodyne
calibration/perspective.txt           P_rect_0k (3x4), R_rect_0k (3x3 unrectified -> rectified), S_rect_0k (w h), ...
calibration/image_02.yaml, image_03.yaml   fisheye (MEI model), OpenCV YAML starting with `%YAML:1.0`
data_poses/{seq}/poses.txt            frame r11 .. t3: 3x4 IMU/GPS -> world, one line per *posed* frame (gaps!)
data_poses/{seq}/cam0_to_world.txt    frame + 4x4 rectified image_00 -> world
data_2d_raw/{seq}/image_0{0,1}/data_rect/{frame}.png, image_0{2,3}/data_rgb/{frame}.png, image_0k/timestamps.txt
data_3d_raw/{seq}/velodyne_points/data/{frame}.bin (float32 x y z reflectance), velodyne_points/timestamps.txt
data_3d_bboxes/{train,train_full}/{seq}.xml
```
Relations (devkit `helpers/project.py`): rectified camera k in {0, 1} -> world = `pose @ camToPose[k] @ inv(R_rect_0k)`;
Velodyne -> IMU = `camToPose[image_00] @ inv(cam0_to_velo)`.
"""
from __future__ import annotations

import calendar
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivepose.errors import DriveposeError
from drivepose.geometry import se3

from ..common import parse_floats, read_text, require_dir, require_file

PERSPECTIVE = ("image_00", "image_01")
FISHEYE = ("image_02", "image_03")
CAMERAS = PERSPECTIVE + FISHEYE
SEQUENCE_FORMAT = "2013_05_28_drive_{:04d}_sync"
ROOT_FIX = "pass the KITTI-360 root: the folder holding calibration/, data_poses/, data_2d_raw/ and data_3d_raw/"

# kittiId -> (name, Cityscapes-style id) of the devkit's helpers/labels.py; globalId = id * 1000 + instanceId.
KITTI_LABELS: dict[int, tuple[str, int]] = {
    1: ("road", 7), 3: ("sidewalk", 8), 2: ("parking", 9), 10: ("rail track", 10), 11: ("building", 11),
    7: ("wall", 12), 8: ("fence", 13), 30: ("guard rail", 14), 31: ("bridge", 15), 32: ("tunnel", 16),
    21: ("pole", 17), 23: ("traffic light", 19), 24: ("traffic sign", 20), 5: ("vegetation", 21),
    4: ("terrain", 22), 9: ("sky", 23), 19: ("person", 24), 20: ("rider", 25), 13: ("car", 26), 14: ("truck", 27),
    34: ("bus", 28), 16: ("caravan", 29), 15: ("trailer", 30), 33: ("train", 31), 17: ("motorcycle", 32),
    18: ("bicycle", 33), 12: ("garage", 34), 6: ("gate", 35), 29: ("stop", 36), 22: ("smallpole", 37),
    25: ("lamp", 38), 26: ("trash bin", 39), 27: ("vending machine", 40), 28: ("box", 41),
    35: ("unknown construction", 42), 36: ("unknown vehicle", 43), 37: ("unknown object", 44),
}


@dataclass(frozen=True)
class Layout:
    root: Path
    sequence: str

    @property
    def calibration(self) -> Path:
        return self.root / "calibration"

    @property
    def cam_to_pose(self) -> Path:
        return self.calibration / "calib_cam_to_pose.txt"

    @property
    def cam_to_velo(self) -> Path:
        return self.calibration / "calib_cam_to_velo.txt"

    @property
    def perspective(self) -> Path:
        return self.calibration / "perspective.txt"

    def fisheye_yaml(self, camera: str) -> Path:
        return self.calibration / f"{camera}.yaml"

    @property
    def poses(self) -> Path:
        return self.root / "data_poses" / self.sequence / "poses.txt"

    @property
    def cam0_to_world(self) -> Path:
        return self.root / "data_poses" / self.sequence / "cam0_to_world.txt"

    def image_dir(self, camera: str) -> Path:
        sub = "data_rect" if camera in PERSPECTIVE else "data_rgb"
        return self.root / "data_2d_raw" / self.sequence / camera / sub

    def image(self, camera: str, frame: int) -> Path:
        return self.image_dir(camera) / f"{int(frame):010d}.png"

    def image_timestamps(self, camera: str) -> Path:
        return self.root / "data_2d_raw" / self.sequence / camera / "timestamps.txt"

    @property
    def velodyne_dir(self) -> Path:
        return self.root / "data_3d_raw" / self.sequence / "velodyne_points" / "data"

    def velodyne(self, frame: int) -> Path:
        return self.velodyne_dir / f"{int(frame):010d}.bin"

    @property
    def velodyne_timestamps(self) -> Path:
        return self.root / "data_3d_raw" / self.sequence / "velodyne_points" / "timestamps.txt"

    def bboxes(self, choice: str = "auto") -> Path | None:
        """The 3D box XML: `auto` prefers train_full/ over train/ (the devkit's glob is ambiguous when both exist)."""
        base = self.root / "data_3d_bboxes"
        if choice == "none":
            return None
        if choice != "auto":
            path = base / choice / f"{self.sequence}.xml"
            require_file(path, "3D box file", f"use an existing folder of {base} or boxes=auto / none")
            return path
        for sub in ("train_full", "train"):
            if (base / sub / f"{self.sequence}.xml").is_file():
                return base / sub / f"{self.sequence}.xml"
        others = sorted(base.glob(f"*/{self.sequence}.xml")) if base.is_dir() else []
        return others[-1] if others else None


def check_root(root: Path) -> None:
    if not Path(root).is_dir():
        raise DriveposeError("KITTI-360 root does not exist", str(root), ROOT_FIX)
    for sub in ("calibration", "data_poses"):
        if not (Path(root) / sub).is_dir():
            raise DriveposeError(f"not a KITTI-360 root: {sub}/ is missing", str(root), ROOT_FIX)


def list_sequences(root: Path) -> list[str]:
    check_root(root)
    return sorted(p.name for p in (Path(root) / "data_poses").iterdir() if (p / "poses.txt").is_file())


def resolve_sequence(name: str | None, available: list[str], root: Path) -> str:
    """`2013_05_28_drive_0007_sync`, or the short forms `0007` / `7`."""
    import difflib

    if name is None:
        if len(available) == 1:
            return available[0]
        raise DriveposeError("no --scene given", str(root),
                             f"choose a sequence with --scene, one of {', '.join(available) or '(none found)'}")
    full = SEQUENCE_FORMAT.format(int(name)) if str(name).isdigit() else str(name)
    if full not in available:
        close = difflib.get_close_matches(full, available, n=1)
        raise DriveposeError(f"no sequence {name!r} with poses", str(Path(root) / "data_poses"),
                             (f"did you mean {close[0]!r}? " if close else "")
                             + f"use one of {', '.join(available) or '(none found)'}")
    return full


# --- calibration ------------------------------------------------------------------------------------------------

def _rigid_3x4(values: np.ndarray, where: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = values.reshape(3, 4)
    return _orthonormal(T, where)


def _orthonormal(T: np.ndarray, where: str) -> np.ndarray:
    """The rigid transform nearest to T (text files round the rotations); refuses what is not near a rotation."""
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise DriveposeError("matrix is not a rotation (R R^T != I or det < 0)", where, "check the file")
    return se3.orthonormalize(T)


def read_cam_to_pose(path: Path) -> dict[str, np.ndarray]:
    """`calib_cam_to_pose.txt`: camera -> IMU/GPS for each `image_0k:` line (4x4)."""
    out = {}
    for n, line in enumerate(read_text(path, "calibration file").splitlines(), 1):
        parts = line.split()
        if not parts or not parts[0].endswith(":"):
            continue
        key = parts[0][:-1]
        out[key] = _rigid_3x4(parse_floats(parts[1:], 12, f"{path}:{n} ({key})"), f"{path}:{n} ({key})")
    return out


def read_cam_to_velo(path: Path) -> np.ndarray:
    """`calib_cam_to_velo.txt`: unrectified image_00 -> Velodyne (4x4)."""
    tokens = read_text(path, "calibration file").split()
    return _rigid_3x4(parse_floats(tokens, 12, str(path)), str(path))


def read_perspective(path: Path) -> dict[str, np.ndarray]:
    """`perspective.txt`: every `KEY: numbers` line whose values are all numbers (`calib_time: 09-Jan-2012 ...`
    and other non-numeric lines are skipped)."""
    out = {}
    for line in read_text(path, "calibration file").splitlines():
        parts = line.split()
        if len(parts) < 2 or not parts[0].endswith(":"):
            continue
        try:
            out[parts[0][:-1]] = np.array([float(x) for x in parts[1:]], dtype=np.float64)
        except ValueError:
            continue
    return out


@dataclass(frozen=True)
class RectifiedCamera:
    K: np.ndarray  # 3x3 = P_rect[:3, :3]
    P: np.ndarray  # 3x4
    R_rect: np.ndarray  # 4x4, unrectified camera -> rectified camera
    width: int
    height: int


def rectified_camera(perspective: dict[str, np.ndarray], camera: str, path: Path) -> RectifiedCamera:
    k = camera[-2:]
    values = {}
    for key, count in ((f"P_rect_{k}", 12), (f"R_rect_{k}", 9), (f"S_rect_{k}", 2)):
        if key not in perspective:
            raise DriveposeError(f"no {key} line for camera {camera}", str(path), "restore the calibration file")
        if len(perspective[key]) != count:
            raise DriveposeError(f"{key} has {len(perspective[key])} numbers, expected {count}", str(path),
                                 "restore the calibration file")
        values[key] = perspective[key]
    P = values[f"P_rect_{k}"].reshape(3, 4)
    R = np.eye(4)
    R[:3, :3] = values[f"R_rect_{k}"].reshape(3, 3)
    R = _orthonormal(R, f"{path} (R_rect_{k})")
    w, h = (int(float(x)) for x in values[f"S_rect_{k}"])
    if w < 1 or h < 1:
        raise DriveposeError(f"S_rect_{k} gives an empty image ({w}x{h})", str(path), "restore the calibration file")
    K = P[:3, :3].copy()
    if abs(K[2, 2] - 1.0) > 1e-9 or abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 1e-9:
        raise DriveposeError(f"P_rect_{k}[:3, :3] is not an intrinsic matrix", str(path),
                             "restore the calibration file")
    return RectifiedCamera(K, P, R, w, h)


def read_fisheye_yaml(path: Path) -> dict:
    """An OpenCV-FileStorage YAML (`%YAML:1.0` first line): skip the directive, put a space after each `key:`
    (as the devkit does) and parse with PyYAML. Returns the MEI parameters."""
    import yaml

    lines = read_text(path, "fisheye calibration").splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]
    text = re.sub(r":([^ \n])", r": \1", "\n".join(lines))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise DriveposeError(f"corrupt fisheye calibration ({str(e).splitlines()[0]})", str(path),
                             "restore the calibration file") from None
    if not isinstance(data, dict):
        raise DriveposeError("corrupt fisheye calibration: not a mapping", str(path), "restore the calibration file")
    try:
        return {
            "model_type": str(data.get("model_type", "MEI")),
            "image_width": int(data["image_width"]), "image_height": int(data["image_height"]),
            "xi": float(data["mirror_parameters"]["xi"]),
            **{k: float(data["distortion_parameters"][k]) for k in ("k1", "k2", "p1", "p2")},
            **{k: float(data["projection_parameters"][k]) for k in ("gamma1", "gamma2", "u0", "v0")},
        }
    except (KeyError, TypeError, ValueError) as e:
        raise DriveposeError(f"fisheye calibration lacks {e}", str(path), "restore the calibration file") from None


# --- poses and timestamps ----------------------------------------------------------------------------------------

def read_pose_file(path: Path, numbers: int) -> tuple[np.ndarray, np.ndarray]:
    """`poses.txt` (numbers=12, 3x4) or `cam0_to_world.txt` (numbers=16, 4x4): frame ids and rigid 4x4 poses."""
    ids, poses = [], []
    for n, line in enumerate(read_text(path, "pose file").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        where = f"{path}:{n}"
        values = parse_floats(parts, numbers + 1, where)
        if values[0] != int(values[0]) or values[0] < 0:
            raise DriveposeError(f"frame index {parts[0]!r} is not a non-negative integer", where,
                                 "re-download data_poses")
        T = np.eye(4)
        T[: numbers // 4, :] = values[1:].reshape(numbers // 4, 4)
        ids.append(int(values[0]))
        poses.append(_orthonormal(T, where))
    if not ids:
        raise DriveposeError("pose file has no poses", str(path), "re-download data_poses")
    ids_a = np.asarray(ids, dtype=np.int64)
    if (np.diff(ids_a) <= 0).any():
        i = int(np.argmax(np.diff(ids_a) <= 0))
        raise DriveposeError(f"frame ids are not increasing ({ids_a[i]} then {ids_a[i + 1]})", str(path),
                             "sort the lines by frame id and drop duplicates, or re-download data_poses")
    return ids_a, np.stack(poses)


_TIMESTAMP = re.compile(r"^\s*(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?\s*$")


def parse_timestamp_ns(text: str) -> int | None:
    """`2013-05-28 08:46:02.917633536` (KITTI format, read as UTC) -> int ns since the epoch; None if malformed."""
    m = _TIMESTAMP.match(text)
    if not m:
        return None
    y, mo, d, h, mi, s = (int(g) for g in m.groups()[:6])
    try:
        seconds = calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0))
    except (ValueError, OverflowError):
        return None
    frac = (m.group(7) or "").ljust(9, "0")
    return seconds * 1_000_000_000 + int(frac)


def read_timestamps(path: Path) -> np.ndarray:
    """One timestamp per line, line k = frame k; malformed lines give -1 (an error only where they are used)."""
    lines = read_text(path, "timestamp file").splitlines()
    out = np.full(len(lines), -1, dtype=np.int64)
    for k, line in enumerate(lines):
        t = parse_timestamp_ns(line)
        if t is not None:
            out[k] = t
    return out


def timestamps_of(all_ns: np.ndarray, frames: np.ndarray, path: Path) -> np.ndarray:
    """The timestamps of `frames`, with one error naming the first frame without a valid line."""
    frames = np.asarray(frames, dtype=np.int64)
    inside = frames < len(all_ns)
    bad = ~inside
    bad[inside] = all_ns[frames[inside]] < 0
    if bad.any():
        f = int(frames[np.argmax(bad)])
        what = "has no line" if f >= len(all_ns) else "has a malformed line"
        raise DriveposeError(f"timestamp file {what} for frame {f} (line {f + 1})", str(path),
                             "restore the file, or restrict the frames with --frames START:END")
    t = all_ns[frames]
    if len(t) > 1 and (np.diff(t) <= 0).any():
        i = int(np.argmax(np.diff(t) <= 0))
        raise DriveposeError(f"timestamps of frames {frames[i]} and {frames[i + 1]} are not increasing", str(path),
                             "restore the file (re-download or re-extract), or leave those frames out with --frames")
    return t


# --- 3D boxes ----------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BoxRecord:
    kitti_id: int  # semanticId (KITTI-360 kittiId)
    instance_id: int
    timestamp: int  # -1 static, else the frame index
    start_frame: int
    end_frame: int
    T_world_from_box: np.ndarray  # rigid, centred on the box
    size: np.ndarray  # extents along box x, y, z
    label: str

    @property
    def name(self) -> str:
        return KITTI_LABELS.get(self.kitti_id, (self.label or "unknown", -1))[0]

    @property
    def global_id(self) -> int:
        """The devkit's globalId: Cityscapes-style label id * 1000 + instanceId."""
        label_id = KITTI_LABELS.get(self.kitti_id, ("", self.kitti_id))[1]
        return int(label_id) * 1000 + int(self.instance_id)


def _opencv_matrix(node, where: str) -> np.ndarray:
    try:
        rows, cols = int(node.find("rows").text), int(node.find("cols").text)
        data = [float(x) for x in node.find("data").text.split()]
    except (AttributeError, TypeError, ValueError) as e:
        raise DriveposeError(f"malformed opencv-matrix ({e})", where, "re-download data_3d_bboxes") from None
    if len(data) != rows * cols:
        raise DriveposeError(f"opencv-matrix has {len(data)} values for {rows}x{cols}", where,
                             "re-download data_3d_bboxes")
    return np.asarray(data, dtype=np.float64).reshape(rows, cols)


def box_from_transform(transform: np.ndarray, vertices: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_from_box, size) of the box whose world corners are `transform[:3,:3] @ v + transform[:3,3]`.

    The size is folded into `transform[:3, :3]` (rotation x scale); `vertices` is normally the unit cube +-0.5.
    """
    M, t = transform[:3, :3], transform[:3, 3]
    scale = np.linalg.norm(M, axis=0)
    if not (np.isfinite(M).all() and (scale > 1e-9).all()):
        raise DriveposeError("box transform is degenerate", where, "re-download data_3d_bboxes")
    U, _, Vt = np.linalg.svd(M / scale)
    R = U @ Vt
    if np.linalg.det(R) < 0:  # a mirrored box: flip one axis (the box is symmetric)
        R[:, 2] *= -1
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre = M @ ((lo + hi) / 2) + t
    return se3.make(R, centre), (hi - lo) * scale


def read_bboxes(path: Path) -> list[BoxRecord]:
    """Every child of the XML root that has a `<transform>` (the devkit's rule)."""
    require_file(path, "3D box file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise DriveposeError(f"corrupt XML ({e})", str(path), "re-download data_3d_bboxes") from None
    out = []
    for k, child in enumerate(root):
        if child.find("transform") is None:
            continue
        where = f"{path}: <{child.tag}> (child {k})"

        def integer(tag: str, default: int | None = None) -> int:
            node = child.find(tag)
            if node is None or node.text is None:
                if default is not None:
                    return default
                raise DriveposeError(f"missing <{tag}>", where, "re-download data_3d_bboxes")
            try:
                return int(node.text.strip())
            except ValueError:
                raise DriveposeError(f"<{tag}> is not an integer: {node.text!r}", where,
                                     "re-download data_3d_bboxes") from None

        transform = _opencv_matrix(child.find("transform"), where)
        if transform.shape != (4, 4):
            raise DriveposeError(f"<transform> is {transform.shape}, expected 4x4", where, "re-download data_3d_bboxes")
        vnode = child.find("vertices")
        vertices = _opencv_matrix(vnode, where) if vnode is not None else np.array(
            [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
        T, size = box_from_transform(transform, vertices, where)
        label = child.find("label")
        out.append(BoxRecord(integer("semanticId"), integer("instanceId"), integer("timestamp", -1),
                             integer("start_frame", -1), integer("end_frame", -1), T, size,
                             (label.text or "").strip() if label is not None else ""))
    return out


def require_layout(layout: Layout) -> None:
    require_dir(layout.calibration, "calibration folder", ROOT_FIX)
    require_file(layout.poses, "poses.txt", "download data_poses for this sequence")
