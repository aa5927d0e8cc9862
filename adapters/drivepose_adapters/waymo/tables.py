"""Waymo Open Dataset v2 parquet components, read with pyarrow alone.

Layout: `<root>[/<split>]/<tag>/<context_name>.parquet`; keys are `key.<field>` columns, data columns
`[<Component>].<dotted.path>`. Transforms are row-major 4x4 in `fixed_size_list<double>[16]` columns. Dtypes are
coerced rather than asserted (the official test files store some as float or string). pyarrow is imported here
only, and this module only from the adapter's methods.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from drivepose.errors import DriveposeError

TAGS_REQUIRED = ("camera_image", "camera_calibration", "lidar", "lidar_calibration", "vehicle_pose")
TAGS_ALL = TAGS_REQUIRED + ("lidar_pose", "lidar_box")
CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT", 6: "REAR_LEFT",
                7: "REAR", 8: "REAR_RIGHT"}
LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
BOX_TYPES = {0: "unknown", 1: "vehicle", 2: "pedestrian", 3: "sign", 4: "cyclist"}
ROLLING_SHUTTER = {0: "UNKNOWN", 1: "TOP_TO_BOTTOM", 2: "LEFT_TO_RIGHT", 3: "BOTTOM_TO_TOP", 4: "RIGHT_TO_LEFT",
                   5: "GLOBAL_SHUTTER"}

K_CONTEXT = "key.segment_context_name"
K_FRAME = "key.frame_timestamp_micros"
K_CAMERA = "key.camera_name"
K_LASER = "key.laser_name"
K_OBJECT = "key.laser_object_id"
CI, CC = "[CameraImageComponent]", "[CameraCalibrationComponent]"
L, LC, LP = "[LiDARComponent]", "[LiDARCalibrationComponent]", "[LiDARPoseComponent]"
VP, LB = "[VehiclePoseComponent]", "[LiDARBoxComponent]"
VEHICLE_TRANSFORM = f"{VP}.world_from_vehicle.transform"
CAMERA_EXTRINSIC = f"{CC}.extrinsic.transform"
_FIX = "re-download this file of the Waymo Open Dataset v2"


# --- locating ------------------------------------------------------------------------------------------------
def _is_component_dir(path: Path) -> bool:
    return any((path / tag).is_dir() for tag in TAGS_REQUIRED)


def _v1_error(where: Path) -> DriveposeError:
    try:
        import waymo_open_dataset  # noqa: F401

        extra = "(the waymo-open-dataset package is installed, but drivepose reads the v2 parquet release only)"
    except ImportError:
        extra = "(reading them needs TensorFlow and the waymo-open-dataset package)"
    return DriveposeError(f"Waymo v1 TFRecord files are not supported {extra}", str(where),
                          "download the v2 parquet release (folders camera_image/, camera_calibration/, lidar/, "
                          "lidar_calibration/, lidar_pose/, vehicle_pose/, lidar_box/) and pass its folder")


def component_dirs(source: Path) -> list[Path]:
    """The folders holding component folders: SOURCE itself, or its split subfolders (training/ ...)."""
    if _is_component_dir(source):
        return [source]
    return [p for p in sorted(source.iterdir()) if p.is_dir() and _is_component_dir(p)] if source.is_dir() else []


def contexts(component_dir: Path) -> list[str]:
    names: set[str] = set()
    for tag in ("vehicle_pose", "camera_image"):
        folder = component_dir / tag
        if folder.is_dir():
            names |= {p.name[: -len(".parquet")] for p in folder.iterdir() if p.name.endswith(".parquet")}
    return sorted(names)


def locate(source: Path | None, context: str | None, split: str | None) -> tuple[Path, str]:
    """(component folder, context name) for SOURCE, --scene and the `split` option."""
    if source is None:
        raise DriveposeError("Waymo needs SOURCE, the folder of the v2 parquet components", "convert waymo",
                             "e.g. drivepose convert waymo /data/waymo_v2 --scene CONTEXT --out scene")
    source = Path(source)
    if source.is_file() and ".tfrecord" in source.name:
        raise _v1_error(source)
    if not source.is_dir():
        raise DriveposeError("Waymo source folder does not exist", str(source),
                             "pass the folder holding camera_image/, lidar/, vehicle_pose/ ... (or their split)")
    dirs = component_dirs(source)
    if split is not None:
        dirs = [d for d in dirs if d.name == split or (d == source and source.name == split)]
        if not dirs and (source / split).is_dir() and _is_component_dir(source / split):
            dirs = [source / split]
        if not dirs:
            raise DriveposeError(f"no split folder {split!r} with Waymo components", str(source),
                                 "leave --split out or use one of the folders under SOURCE")
    if not dirs:
        if any(".tfrecord" in p.name for p in source.iterdir()):
            raise _v1_error(source)
        raise DriveposeError("not a Waymo v2 folder: no component folder (camera_image/, lidar/, vehicle_pose/ ...)",
                             str(source), "pass the folder holding the v2 parquet component folders")
    found = {d: contexts(d) for d in dirs}
    if context is None:
        all_names = sorted({c for names in found.values() for c in names})
        if len(all_names) == 1:
            return next(d for d, names in found.items() if all_names[0] in names), all_names[0]
        if not all_names:
            raise DriveposeError("no context (.parquet file) in the Waymo components", str(source),
                                 "check the download")
        raise DriveposeError(f"{len(all_names)} contexts in the Waymo folder; which one?", str(source),
                             f"pass --scene (one of {', '.join(all_names[:5])}{' ...' if len(all_names) > 5 else ''})")
    for d, names in found.items():
        if context in names:
            return d, context
    everything = sorted({c for names in found.values() for c in names})
    raise DriveposeError(f"no context {context!r} in the Waymo folder", str(source),
                         f"use one of {', '.join(everything[:5])}{' ...' if len(everything) > 5 else ''}"
                         if everything else "check the download")


def table_path(component_dir: Path, tag: str, context: str, required: bool = True) -> Path | None:
    path = component_dir / tag / f"{context}.parquet"
    if path.is_file():
        return path
    if required:
        raise DriveposeError(f"missing table {tag!r} for context {context}", str(path),
                             f"download the {tag} component of the v2 release into {component_dir / tag}")
    return None


# --- reading -------------------------------------------------------------------------------------------------
def _corrupt(path: Path, e: Exception) -> DriveposeError:
    return DriveposeError(f"corrupt or truncated parquet file ({type(e).__name__}: {e})", str(path), _FIX)


def schema(path: Path) -> pa.Schema:
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError) as e:
        raise _corrupt(path, e) from None


def check_columns(path: Path, columns: Iterable[str]) -> None:
    names = set(schema(path).names)
    for c in columns:
        if c not in names:
            raise DriveposeError(f"table lacks column {c!r}", str(path), _FIX)


def read_table(path: Path, columns: Sequence[str], optional: Sequence[str] = ()) -> pa.Table:
    """The `columns` (all required) and the `optional` columns present of one component file."""
    names = set(schema(path).names)
    for c in columns:
        if c not in names:
            raise DriveposeError(f"table lacks column {c!r}", str(path), _FIX)
    wanted = list(columns) + [c for c in optional if c in names]
    try:
        return pq.read_table(path, columns=wanted)
    except (pa.ArrowException, OSError) as e:
        raise _corrupt(path, e) from None


def read_full(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise _corrupt(path, e) from None


def filter_context(table: pa.Table, context: str) -> pa.Table:
    if K_CONTEXT not in table.column_names:
        return table
    values = np.array([str(v) for v in table.column(K_CONTEXT).to_pylist()])
    return table.filter(pa.array(values == context))


def column(table: pa.Table, name: str) -> list[Any]:
    return table.column(name).to_pylist()


def ints(table: pa.Table, name: str, where: str, names: dict[int, str] | None = None) -> np.ndarray:
    """Integer key column (int8 .. int64, or strings of digits / enum names)."""
    by_name = {v: k for k, v in (names or {}).items()}
    out = []
    for v in table.column(name).to_pylist():
        if isinstance(v, str):
            v = by_name.get(v.strip().upper(), v)
        try:
            out.append(int(v))
        except (TypeError, ValueError):
            raise DriveposeError(f"column {name!r} holds {v!r}, not an integer key", where, _FIX) from None
    return np.asarray(out, dtype=np.int64)


def floats(table: pa.Table, name: str) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in table.column(name).to_pylist()], dtype=np.float64)


def transforms(table: pa.Table, name: str, where: str) -> np.ndarray:
    """(N, 4, 4) float64 from a row-major 16-value list column."""
    out = []
    for i, v in enumerate(table.column(name).to_pylist()):
        if v is None or len(v) != 16 or any(x is None for x in v):
            raise DriveposeError(f"row {i}: {name} is not 16 numbers", where, _FIX)
        out.append(v)
    return np.asarray(out, dtype=np.float64).reshape(-1, 4, 4)


def transforms_array(T: np.ndarray, field: pa.Field) -> pa.Array:
    """A column of the same Arrow type as `field` holding the row-major transforms T (N, 4, 4)."""
    flat = np.asarray(T, dtype=np.float64).reshape(-1)
    typ = field.type
    value_type = typ.value_type if pa.types.is_list(typ) or pa.types.is_fixed_size_list(typ) \
        or pa.types.is_large_list(typ) else pa.float64()
    values = pa.array(flat, type=pa.float64()).cast(value_type)
    if pa.types.is_fixed_size_list(typ):
        arr = pa.FixedSizeListArray.from_arrays(values, typ.list_size)
    else:
        offsets = pa.array(np.arange(0, len(flat) + 1, 16, dtype=np.int32))
        arr = pa.ListArray.from_arrays(offsets, values)
    return arr.cast(typ) if arr.type != typ else arr


class RowReader:
    """Rows of one big component file (camera_image, lidar, lidar_pose) fetched by key, one row group at a time,
    so memory stays at one row group whatever the file size."""

    def __init__(self, path: Path, key_columns: Sequence[str], key_names: Sequence[dict[int, str] | None],
                 context: str):
        self.path = path
        check_columns(path, key_columns)
        try:
            self.file = pq.ParquetFile(path)
            keys = self.file.read(columns=list(key_columns) + ([K_CONTEXT] if K_CONTEXT not in key_columns
                                                               and K_CONTEXT in self.file.schema_arrow.names else []))
        except (pa.ArrowException, OSError) as e:
            raise _corrupt(path, e) from None
        sizes = [self.file.metadata.row_group(i).num_rows for i in range(self.file.metadata.num_row_groups)]
        self._starts = np.cumsum([0] + sizes)
        cols = [ints(keys, c, str(path), n) for c, n in zip(key_columns, key_names)]
        ctx = (np.array([str(v) for v in keys.column(K_CONTEXT).to_pylist()]) == context
               if K_CONTEXT in keys.column_names else np.ones(keys.num_rows, bool))
        self.index: dict[tuple, int] = {}
        for row in range(keys.num_rows):
            if ctx[row]:
                self.index.setdefault(tuple(int(c[row]) for c in cols), row)
        self._group: int | None = None
        self._columns: tuple[str, ...] = ()
        self._table: pa.Table | None = None

    def __contains__(self, key: tuple) -> bool:
        return key in self.index

    def row(self, key: tuple, columns: Sequence[str]) -> dict[str, Any]:
        if key not in self.index:
            raise DriveposeError(f"no row for key {key}", str(self.path), _FIX)
        g = self.index[key]
        group = int(np.searchsorted(self._starts, g, side="right") - 1)
        if group != self._group or tuple(columns) != self._columns:
            try:
                self._table = self.file.read_row_group(group, columns=list(columns))
            except (pa.ArrowException, OSError) as e:
                raise _corrupt(self.path, e) from None
            self._group, self._columns = group, tuple(columns)
        one = self._table.slice(g - int(self._starts[group]), 1)
        return {c: one.column(c)[0] for c in columns}


def list_values(scalar: Any, dtype, where: str) -> np.ndarray:
    """numpy array of a list scalar (range image values), without going through Python lists."""
    if scalar is None or not scalar.is_valid:
        raise DriveposeError("value is null", where, _FIX)
    return np.asarray(scalar.values.to_numpy(zero_copy_only=False), dtype=dtype)


def range_image(row: dict[str, Any], prefix: str, channels: int, where: str) -> np.ndarray:
    """(H, W, channels) float32 range image from `<prefix>.values` / `<prefix>.shape` of one row."""
    shape_scalar = row[f"{prefix}.shape"]
    shape = shape_scalar.as_py() if shape_scalar is not None and shape_scalar.is_valid else None
    if not shape or len(shape) != 3 or any(s is None or s <= 0 for s in shape) or shape[2] != channels:
        raise DriveposeError(f"range image shape {shape} is not [H, W, {channels}]", where, _FIX)
    values = list_values(row[f"{prefix}.values"], np.float32, where)
    need = int(np.prod(shape))
    if values.size != need:
        raise DriveposeError(f"truncated range image: {values.size} values for shape {shape} ({need} needed)",
                             where, _FIX)
    return values.reshape(shape)
