"""Helpers shared by the dataset adapters (KITTI-360, nuScenes, ...).

- `CommonOptions`: the options every dataset adapter's `Config` inherits, so that
  `drivepose convert DATASET SOURCE --scene S --out DIR --cameras a,b --frames 0:100 --downscale 2 --copy-images
  --dynamic-mask-margin-m 0.3` means the same thing for every dataset (see docs/adapters.md).
- Input checks that fail with one `DriveposeError` naming the file: `require_dir`, `require_file`, `read_scan`
  (truncated binary scans), `open_image` (missing, corrupt or wrongly sized images), `read_text`.
- Frame writing: `write_camera_frames` (link / copy / downscale images, dynamic masks) and `write_lidar_frames`
  (moving points removed) on top of `drivepose.format.SceneWriter`, which is atomic: an error anywhere leaves
  nothing at `--out`.
- `DynamicObjects`: moving boxes -> camera masks and LiDAR point removal through `drivepose.dynamic`.
- `make_subsequences`: the paper's subsequence presets (`drivepose.subsequences.PRESETS`).

No `from __future__ import annotations` here: the CLI's `--option value` coercion reads the real field types.
"""
import dataclasses
import difflib
import os
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterable, Sequence

import numpy as np

from drivepose.downscale import downscale_rgb
from drivepose.errors import ConfigError, DriveposeError
from drivepose.model import Boxes, PoseSet, Sensor

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
REPAIR_FILE = "fix the line or restore the file (re-download or re-extract)"


def _help(text: str) -> dict:
    return {"help": text}


@dataclass
class CommonOptions:
    """Options shared by every dataset adapter (fields are inherited by each adapter's Config)."""

    adapter_name: ClassVar[str] = "adapter"  # used in error messages

    cameras: list[str] | str | None = field(default=None, metadata=_help(
        "cameras to convert, comma-separated (e.g. image_00,image_01), or 'all'; default: the adapter's default set"))
    frames: str | None = field(default=None, metadata=_help(
        "START:END, half-open like a Python slice (either end may be left out); see the adapter for what a frame "
        "number is"))
    downscale: int = field(default=1, metadata=_help(
        "divide image width and height by this integer (box filter; images are cropped to a multiple first)"))
    link_images: bool = field(default=True, metadata=_help(
        "symlink the dataset's images into the scene instead of copying them (not with downscale > 1)"))
    copy_images: bool = field(default=False, metadata=_help("copy the dataset's images into the scene"))
    masks: bool = field(default=True, metadata=_help("write dynamic masks from the moving 3D boxes"))
    remove_dynamic_points: bool = field(default=True, metadata=_help(
        "drop LiDAR points inside the (enlarged) moving boxes"))
    dynamic_mask_margin_m: float = field(default=0.5, metadata=_help(
        "enlarge every moving box by this much on each side for masks and point removal (metres)"))
    subsequence_preset: str | None = field(default="auto", metadata=_help(
        "subsequence preset of drivepose.subsequences.PRESETS; 'auto' = the dataset's, 'none' = no subsequences"))
    subsequence_length_m: float | None = field(default=None, metadata=_help(
        "override the preset's subsequence length (metres)"))
    overwrite: bool = field(default=False, metadata=_help("replace an existing scene at --out"))

    def __post_init__(self):
        where = f"{self.adapter_name} config"
        self.cameras = parse_camera_list(self.cameras, f"{where}: cameras")
        parse_frames(self.frames, f"{where}: frames")
        if isinstance(self.downscale, bool) or not isinstance(self.downscale, int) or self.downscale < 1:
            raise ConfigError(f"downscale must be an integer >= 1, got {self.downscale!r}", f"{where}: downscale",
                              "use e.g. --downscale 2")
        if not (np.isfinite(self.dynamic_mask_margin_m) and self.dynamic_mask_margin_m >= 0):
            raise ConfigError(f"dynamic_mask_margin_m must be >= 0, got {self.dynamic_mask_margin_m!r}",
                              f"{where}: dynamic_mask_margin_m", "use e.g. 0.5")
        if self.subsequence_length_m is not None and not self.subsequence_length_m > 0:
            raise ConfigError(f"subsequence_length_m must be positive, got {self.subsequence_length_m!r}",
                              f"{where}: subsequence_length_m", "use e.g. --subsequence-length-m 30")

    # --- derived settings -------------------------------------------------------------------------------------
    @property
    def image_mode(self) -> str:
        """'link', 'copy' or 'write' (re-encoded: downscaled images)."""
        if self.downscale > 1:
            return "write"
        return "copy" if self.copy_images or not self.link_images else "link"

    def frame_range(self) -> tuple[int, int | None]:
        return parse_frames(self.frames, "frames")


def parse_camera_list(value: Any, where: str) -> list[str] | None:
    """None, a list of names, or one comma-separated string -> list of names (None = adapter default)."""
    if value is None:
        return None
    if isinstance(value, str):
        names = [v.strip() for v in value.split(",") if v.strip()]
    elif isinstance(value, (list, tuple)):
        names = [str(v).strip() for v in value if str(v).strip()]
    else:
        raise ConfigError(f"cameras must be comma-separated names, got {value!r}", where, "e.g. --cameras a,b")
    if not names:
        raise ConfigError("no camera named", where, "give at least one camera, or leave the option out")
    if len(set(names)) != len(names):
        raise ConfigError(f"a camera is named twice in {names}", where, "name each camera once")
    return names


def parse_frames(text: str | None, where: str) -> tuple[int, int | None]:
    """'START:END' (half-open, either may be empty) -> (start, end or None). None -> (0, None)."""
    if text is None:
        return 0, None
    s = str(text).strip()
    parts = s.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0].strip() else 0
        end = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise ConfigError(f"frames must be START:END, got {text!r}", where,
                          "e.g. --frames 500:1000, --frames 500: or --frames :100") from None
    if start < 0 or (end is not None and end <= start):
        raise ConfigError(f"frames {text!r} selects nothing (need 0 <= START < END)", where,
                          "give END > START, e.g. --frames 0:100, or leave END out (--frames 100:)")
    return start, end


def select_cameras(requested: list[str] | None, available: Sequence[str], default: Sequence[str],
                   unsupported: dict[str, str] | None = None, where: str = "--cameras") -> list[str]:
    """The cameras to convert: `requested` checked against `available` (and `unsupported`: name -> reason);
    `all` is every supported camera."""
    unsupported = unsupported or {}
    if requested is not None and list(requested) == ["all"]:
        requested = [c for c in available if c not in unsupported]
    names = list(default) if requested is None else list(requested)
    for name in names:
        if name in unsupported:
            raise DriveposeError(f"camera {name!r} is not supported yet: {unsupported[name]}", where,
                                 f"choose among {', '.join(c for c in available if c not in unsupported)}")
        if name not in available:
            close = difflib.get_close_matches(name, list(available), n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise DriveposeError(f"no camera {name!r} in this dataset/scene", where,
                                 f"{hint}choose among {', '.join(c for c in available if c not in unsupported)}")
    return names


# --- input checks ---------------------------------------------------------------------------------------------

def require_dir(path: Path, what: str, fix: str | None = None) -> Path:
    if not Path(path).is_dir():
        raise DriveposeError(f"{what} is missing", str(path), fix or "restore the folder (re-download or re-extract)")
    return Path(path)


def require_file(path: Path, what: str, fix: str | None = None) -> Path:
    if not Path(path).is_file():
        raise DriveposeError(f"{what} is missing", str(path), fix or "restore the file (re-download or re-extract)")
    return Path(path)


def check_files_exist(paths: Sequence[Path], what: str, fix: str) -> None:
    """One error naming the first missing file of `paths` (one directory listing per folder, no stat per file)."""
    listing: dict[Path, set[str]] = {}
    missing = []
    for p in paths:
        p = Path(p)
        if p.parent not in listing:
            try:
                listing[p.parent] = set(os.listdir(p.parent))
            except OSError:
                listing[p.parent] = set()
        if p.name not in listing[p.parent]:
            missing.append(p)
    if missing:
        raise DriveposeError(f"{len(missing)} of {len(paths)} {what} are missing (first: {missing[0].name})",
                             str(missing[0]), fix)


def read_text(path: Path, what: str) -> str:
    require_file(path, what)
    try:
        return Path(path).read_text()
    except UnicodeDecodeError as e:
        raise DriveposeError(f"{what} is not a text file ({e})", str(path), "re-download the file") from None


def read_scan(path: Path, columns: int, what: str = "LiDAR scan") -> np.ndarray:
    """A raw little-endian float32 scan (N, columns); non-finite rows are dropped."""
    require_file(path, what)
    size = os.path.getsize(path)
    if size == 0:
        raise DriveposeError(f"{what} is empty (0 bytes)", str(path), "re-download or re-extract the file")
    if size % (4 * columns):
        raise DriveposeError(f"{what} is truncated: {size} bytes is not a whole number of points of {columns} "
                             f"float32 ({4 * columns} bytes)", str(path), "re-download or re-extract the file")
    pts = np.fromfile(path, dtype="<f4").reshape(-1, columns)
    finite = np.isfinite(pts).all(axis=1)
    return pts if finite.all() else pts[finite]


def open_image(path: Path, expected_size: tuple[int, int] | None = None, what: str = "image"):
    """The decoded image as a PIL RGB image; one error naming the file if it is missing, corrupt or mis-sized."""
    from PIL import Image, UnidentifiedImageError

    require_file(path, what)
    try:
        with Image.open(path) as im:
            im.load()
            rgb = im.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError) as e:
        raise DriveposeError(f"corrupt {what}: {e}", str(path), "re-download or re-extract the file") from None
    if expected_size is not None and tuple(rgb.size) != tuple(expected_size):
        raise DriveposeError(f"{what} is {rgb.size[0]}x{rgb.size[1]} px, the calibration says "
                             f"{expected_size[0]}x{expected_size[1]}", str(path), "check the dataset version")
    return rgb


def parse_floats(tokens: Iterable[str], count: int | None, where: str, fix: str = REPAIR_FILE) -> np.ndarray:
    """The numbers of one line of a text file (`where` names the file and line); all finite, `count` of them."""
    tokens = list(tokens)
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as e:
        raise DriveposeError(f"not a number ({e})", where, fix) from None
    if count is not None and len(values) != count:
        raise DriveposeError(f"expected {count} numbers, got {len(values)}", where, fix)
    if not np.isfinite(values).all():
        bad = tokens[int(np.argmin(np.isfinite(values)))]
        raise DriveposeError(f"non-finite number {bad!r}", where, fix)
    return values


def check_output(out: Path, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and not overwrite:
        raise DriveposeError("output already exists", str(out), "choose another --out or pass --overwrite")
    return out


# --- cameras ----------------------------------------------------------------------------------------------------

def downscaled_sensor(sensor: Sensor, factor: int) -> Sensor:
    """The camera after cropping to a multiple of `factor` (right/bottom) and box-downsampling by `factor`
    (`CameraModel.downscaled`: pixel centres follow OpenCV's convention, u' = (u + 0.5) / factor - 0.5)."""
    if factor == 1:
        return sensor
    if int(sensor.width) // factor < 1 or int(sensor.height) // factor < 1:
        raise DriveposeError(f"downscale {factor} leaves no pixel of a {sensor.width}x{sensor.height} image",
                             f"sensor {sensor.name}", "use a smaller --downscale")
    camera = sensor.camera.downscaled(factor)
    return dataclasses.replace(sensor, width=camera.width, height=camera.height, K=camera.K)


# --- dynamic objects --------------------------------------------------------------------------------------------

class DynamicObjects:
    """The moving boxes of a scene, interpolated per frame time, for camera masks and LiDAR point removal."""

    def __init__(self, boxes: Boxes, margin_m: float):
        self.margin_m = float(margin_m)
        self.moving = boxes.select(np.asarray(boxes.moving, bool)) if len(boxes) else Boxes.empty()
        self._cache: dict[int, Boxes] = {}

    @property
    def active(self) -> bool:
        return len(self.moving) > 0

    def at(self, timestamp_ns: int) -> Boxes:
        from drivepose.dynamic import boxes_at

        t = int(timestamp_ns)
        if t not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[t] = boxes_at(self.moving, t) if self.active else Boxes.empty()
        return self._cache[t]

    def mask(self, sensor: Sensor, T_world_from_camera: np.ndarray, timestamp_ns: int) -> np.ndarray:
        from drivepose.dynamic import camera_mask

        return camera_mask(sensor.camera, T_world_from_camera, self.at(timestamp_ns), self.margin_m)

    def filter(self, points: np.ndarray, T_world_from_sensor: np.ndarray, timestamp_ns: int) -> np.ndarray:
        from drivepose.dynamic import filter_scan

        live = self.at(timestamp_ns)
        return filter_scan(points, T_world_from_sensor, live, self.margin_m) if len(live) else points


# --- frame writing ----------------------------------------------------------------------------------------------

def write_camera_frames(writer, sensor: Sensor, timestamps_ns: np.ndarray, paths: Sequence[Path],
                        T_world_from_camera: np.ndarray, options: CommonOptions, dynamic: DynamicObjects | None,
                        progress, what: str = "image") -> dict[str, Any]:
    """Add camera `sensor` (native resolution) with one image per timestamp; returns statistics.

    Every image is decoded and checked against the calibrated size, then linked, copied or (with downscale)
    re-encoded as PNG. Masks (255 = dynamic) are written when `dynamic` is active and `options.masks`.
    """
    mode = options.image_mode
    out_sensor = downscaled_sensor(sensor, options.downscale)
    exts = {Path(p).suffix.lower() for p in paths}
    if mode != "write" and (len(exts) != 1 or not exts <= set(IMAGE_EXTENSIONS)):
        mode = "write"  # mixed or unusual extensions: re-encode as PNG
    data_ext = (exts.pop() if mode != "write" else ".png") if paths else ".png"
    if data_ext == ".jpeg":
        data_ext = ".jpg"
    writer.add_sensor(out_sensor, timestamps_ns, data_ext=data_ext)
    use_masks = bool(options.masks and dynamic is not None and dynamic.active)
    masked = 0
    with progress.task(f"{sensor.name}: images", total=len(paths)) as task:
        for i, path in enumerate(paths):
            rgb = open_image(Path(path), (int(sensor.width), int(sensor.height)), what)
            if mode == "write":
                writer.write_image(sensor.name, i, downscale_rgb(rgb, options.downscale))
            else:
                writer.link_image(sensor.name, i, Path(path), copy=(mode == "copy"))
            if use_masks:
                m = dynamic.mask(out_sensor, T_world_from_camera[i], int(timestamps_ns[i]))
                masked += int(m.sum())
                writer.write_mask(sensor.name, i, m)
            task.advance(1)
    pixels = len(paths) * out_sensor.width * out_sensor.height
    return {"frames": len(paths), "images": mode, "masks": use_masks,
            "masked_fraction": (masked / pixels) if use_masks and pixels else 0.0}


def write_lidar_frames(writer, sensor: Sensor, timestamps_ns: np.ndarray, paths: Sequence[Path],
                       read: Callable[[Path], np.ndarray], T_world_from_lidar: np.ndarray, options: CommonOptions,
                       dynamic: DynamicObjects | None, progress) -> dict[str, Any]:
    """Add LiDAR `sensor` with one scan per timestamp (`read(path)` -> (N, C) in the sensor frame)."""
    writer.add_sensor(sensor, timestamps_ns)
    remove = bool(options.remove_dynamic_points and dynamic is not None and dynamic.active)
    total = removed = 0
    with progress.task(f"{sensor.name}: scans", total=len(paths)) as task:
        for i, path in enumerate(paths):
            pts = read(Path(path))
            total += len(pts)
            if remove:
                kept = dynamic.filter(pts, T_world_from_lidar[i], int(timestamps_ns[i]))
                removed += len(pts) - len(kept)
                pts = kept
            writer.write_points(sensor.name, i, np.ascontiguousarray(pts, dtype=np.float32))
            task.advance(1)
    return {"frames": len(paths), "points": total, "dynamic_points_removed": removed}


# --- subsequences -----------------------------------------------------------------------------------------------

def make_subsequences(options: CommonOptions, dataset: str, pose_set: PoseSet, reference_ns: np.ndarray,
                      progress, **overrides: Any) -> tuple[list, dict[str, Any]]:
    """Subsequences of the reference sensor's path with the preset (and `overrides` such as first_index).

    Returns (subsequences, a description for the scene metadata). A drive too short for one piece gets none.
    """
    from drivepose.subsequences import PRESETS, frames_trajectory, split_by_distance

    preset = options.subsequence_preset
    if preset is None or str(preset).lower() == "none":
        return [], {"preset": None}
    name = dataset if preset == "auto" else str(preset)
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=1)
        raise DriveposeError(f"no subsequence preset {name!r}", "subsequence_preset",
                             (f"did you mean {close[0]!r}? " if close else "") + f"use one of {sorted(PRESETS)}, "
                             "'auto' or 'none'")
    settings = {**PRESETS[name], **overrides}
    if options.subsequence_length_m is not None:
        settings["length_m"] = float(options.subsequence_length_m)
    description = {"preset": name, **settings}
    first = int(settings.get("first_index", 0))
    if first >= len(reference_ns):
        progress.log(f"no subsequences: the preset starts at reference frame {first}, the scene has "
                     f"{len(reference_ns)}")
        return [], {**description, "note": "scene shorter than the preset's first frame"}
    pieces = split_by_distance(frames_trajectory(pose_set, reference_ns), **settings)
    if not pieces:
        progress.log(f"no subsequences: the drive is shorter than {settings['length_m']} m after frame {first}")
    return pieces, description


# --- times and exports shared by the adapters ------------------------------------------------------------
def seconds_to_ns(value: Any, where: str) -> int:
    """int64 ns of a time in seconds, exact for the decimal text of the value (a float is read through its
    shortest repr, e.g. 1553640000.207461 -> 1553640000207461000 ns)."""
    try:
        if isinstance(value, bool) or value is None:
            raise TypeError
        d = value if isinstance(value, Decimal) else Decimal(repr(value) if isinstance(value, float) else str(value))
        if not d.is_finite():
            raise ValueError
        return int((d * 1_000_000_000).to_integral_value())
    except (TypeError, ValueError, InvalidOperation):
        raise DriveposeError(f"not a time in seconds: {value!r}", where, REPAIR_FILE) from None


def merge_pose_samples(parts: Sequence[tuple[np.ndarray, np.ndarray]],
                       agree_atol: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Pose samples of several sources, `parts` = [(timestamps_ns, T_world_from_x)], as one trajectory's samples:
    in time order, one per distinct time (on a shared time the earlier part wins). Returns the times, poses, the
    part of each kept sample, and how many times were shared and, of those, how many poses disagree (by more than
    `agree_atol` in any matrix entry)."""
    t = np.concatenate([np.asarray(ns, np.int64) for ns, _ in parts])
    T = np.concatenate([np.asarray(X, np.float64).reshape(-1, 4, 4) for _, X in parts])
    part = np.concatenate([np.full(len(ns), k) for k, (ns, _) in enumerate(parts)])
    order = np.lexsort((part, t))
    t, T, part = t[order], T[order], part[order]
    shared = np.r_[False, np.diff(t) == 0]
    first = np.maximum.accumulate(np.where(shared, 0, np.arange(len(t))))
    disagree = int((np.abs(T[shared] - T[first[shared]]).max(axis=(1, 2)) > agree_atol).sum()) if shared.any() else 0
    keep = ~shared
    return t[keep], T[keep], part[keep], {"shared_times": int(shared.sum()), "disagreeing_shared_times": disagree}


def prepare_export_dir(out: Path) -> None:
    """`out` must not exist or be an empty directory (removed here, so that it can be created atomically)."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise DriveposeError("export target exists and is not a directory", str(out), "choose another --out")
    if out.is_dir():
        if any(out.iterdir()):
            raise DriveposeError("export target exists and is not empty", str(out), "choose another --out")
        out.rmdir()
