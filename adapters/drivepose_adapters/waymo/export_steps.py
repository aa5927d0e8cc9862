"""The steps of `WaymoAdapter.export`: find the original context, move the reference LiDAR's change into the
poses, rewrite vehicle_pose, camera_calibration and (for a trajectory holding the image poses) camera_image, write
the export folder.

Imported only from the adapter's methods (it imports pyarrow through `tables`).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from drivepose.atomic import atomic_directory
from drivepose.errors import DriveposeError
from drivepose.export.overlay import add_readme_note
from drivepose.geometry import se3
from drivepose.model import PoseSet
from drivepose.progress import Progress

from ..common import seconds_to_ns
from . import tables as tb
from .config import Config
from .convert_steps import IMAGE_POSE, IMAGE_POSE_TIME, T_WAYMO_FROM_OPENCV, camera_name, laser_name, lidar_sensor_name


def original_context(scene: Any, config: Config) -> tuple[Path, str, int, str]:
    """The component folder and context the scene was converted from, its vehicle pose time offset (ns) and its
    `camera_poses` ('merged': the trajectory holds the images' own vehicle poses)."""
    src = scene.meta.get("source") or {}
    if src.get("adapter") != "waymo":
        raise DriveposeError(f"scene was converted by {src.get('adapter')!r}, not waymo", str(scene.path),
                             "export it with its own dataset's format")
    ctx = str(src.get("context", ""))
    if config.export_source:
        cdir, ctx = tb.locate(Path(config.export_source), ctx, None)
    else:
        cdir = Path(src.get("component_dir", ""))
        if not cdir.is_dir():
            raise DriveposeError("the original Waymo folder is not there", str(cdir),
                                 "pass it with --set export_source=/path/to/waymo_v2")
    meta = scene.metadata.get("waymo") or {}
    conversion = src.get("config") or {}
    if "vehicle_pose_time_offset" in meta:
        offset_ns = int(meta["vehicle_pose_time_offset"]["ns"])
    else:  # converted with a fixed offset
        offset_ns = int(round(float(conversion.get("vehicle_pose_time_offset_ms") or 50.0) * 1e6))
    return cdir, ctx, offset_ns, str(meta.get("camera_poses", conversion.get("camera_poses", "rig")))


def reference_gauge(lc_path: Path, ctx: str, ps: PoseSet, progress: Progress) -> np.ndarray:
    """G with T_world_from_vehicle_written = T_world_from_rig @ G: lidar_calibration is kept, so the reference
    LiDAR's change moves into the poses. Logs every LiDAR extrinsic that is then not written."""
    lc = tb.filter_context(tb.read_table(lc_path, [tb.K_LASER, f"{tb.LC}.extrinsic.transform"]), ctx)
    E_orig = {lidar_sensor_name(laser_name(i)): E for i, E in
              zip(tb.ints(lc, tb.K_LASER, str(lc_path), tb.LASER_NAMES),
                  tb.transforms(lc, f"{tb.LC}.extrinsic.transform", str(lc_path)))}
    G = np.eye(4)
    if ps.reference_sensor in E_orig:
        G = ps.extrinsics[ps.reference_sensor] @ se3.inverse(E_orig[ps.reference_sensor])
    G_inv = se3.inverse(G)
    for sensor, T in ps.extrinsics.items():
        if sensor in E_orig:
            rot, trans = se3.relative_error(G_inv @ T, E_orig[sensor])
            if rot > 1e-7 or trans > 1e-9:
                progress.log(f"waymo export: {sensor}'s extrinsic differs from lidar_calibration by "
                             f"{float(rot):.4f}° / {float(trans) * 100:.2f} cm and is not written "
                             "(lidar_calibration is not exported)")
    return G


def context_rows(table: pa.Table, ctx: str) -> np.ndarray:
    """Which rows of a component table belong to the context (all of them without a context column)."""
    if tb.K_CONTEXT not in table.column_names:
        return np.ones(table.num_rows, bool)
    return np.array([str(v) == ctx for v in table.column(tb.K_CONTEXT).to_pylist()], bool)


def rewrite_vehicle_pose(path: Path, ctx: str, ps: PoseSet, G: np.ndarray, offset_ns: int) -> tuple[pa.Table, int]:
    """vehicle_pose with the pose set's rig pose at every frame inside its trajectory; the number replaced."""
    vp = tb.read_full(path)
    tb.check_columns(path, [tb.K_FRAME, tb.VEHICLE_TRANSFORM])
    ours = context_rows(vp, ctx)
    t = tb.ints(vp, tb.K_FRAME, str(path)) * 1000 + offset_ns
    traj = ps.trajectory
    replace = ours & (t >= traj.start_ns) & (t <= traj.end_ns)
    V = tb.transforms(vp, tb.VEHICLE_TRANSFORM, str(path))
    if replace.any():
        V[replace] = ps.T_world_from_rig(t[replace]) @ G
    i = vp.schema.get_field_index(tb.VEHICLE_TRANSFORM)
    return vp.set_column(i, vp.schema.field(i), tb.transforms_array(V, vp.schema.field(i))), int(replace.sum())


def rewrite_camera_calibration(path: Path, ctx: str, ps: PoseSet, G: np.ndarray) -> tuple[pa.Table, list[str]]:
    """camera_calibration with the extrinsic of every camera of the pose set (back in Waymo camera axes); the
    cameras written."""
    G_inv = se3.inverse(G)
    cc = tb.read_full(path)
    tb.check_columns(path, [tb.K_CAMERA, tb.CAMERA_EXTRINSIC])
    ours = context_rows(cc, ctx)
    cam = tb.ints(cc, tb.K_CAMERA, str(path), tb.CAMERA_NAMES)
    X = tb.transforms(cc, tb.CAMERA_EXTRINSIC, str(path))
    cameras_written = []
    for r, cid in enumerate(cam):
        name = camera_name(cid)
        if ours[r] and name in ps.extrinsics:
            X[r] = G_inv @ ps.extrinsics[name] @ se3.inverse(T_WAYMO_FROM_OPENCV)
            cameras_written.append(name)
    i = cc.schema.get_field_index(tb.CAMERA_EXTRINSIC)
    return cc.set_column(i, cc.schema.field(i), tb.transforms_array(X, cc.schema.field(i))), cameras_written


def rewrite_camera_image(path: Path, ctx: str, ps: PoseSet, G: np.ndarray, dest: Path) -> int:
    """camera_image with the pose set's rig pose at every image whose pose_timestamp is a sample time of its
    trajectory (the other rows and every other column kept), streamed one row group at a time to `dest`; the
    number of images replaced."""
    tb.check_columns(path, [tb.K_FRAME, IMAGE_POSE, IMAGE_POSE_TIME])
    samples = ps.trajectory.timestamps_ns
    replaced = 0
    try:
        source = pq.ParquetFile(path)
        schema = source.schema_arrow
        i = schema.get_field_index(IMAGE_POSE)
        with pq.ParquetWriter(dest, schema) as writer:
            for g in range(source.metadata.num_row_groups):
                group = source.read_row_group(g)
                times = group.column(IMAGE_POSE_TIME).to_pylist()
                ns = np.array([seconds_to_ns(t, f"{path}: pose_timestamp") if t is not None else -1 for t in times],
                              dtype=np.int64)
                replace = context_rows(group, ctx) & np.isin(ns, samples)
                if replace.any():
                    T = tb.transforms(group, IMAGE_POSE, str(path))
                    T[replace] = ps.T_world_from_rig(ns[replace]) @ G
                    group = group.set_column(i, schema.field(i), tb.transforms_array(T, schema.field(i)))
                    replaced += int(replace.sum())
                writer.write_table(group)
    except (pa.ArrowException, OSError) as e:
        raise DriveposeError(f"could not rewrite camera_image ({type(e).__name__}: {e})", str(path),
                             "check the file and the free space of the export folder") from None
    return replaced


def offset_ms_text(offset_ns: int) -> str:
    """The offset in ms, as exact decimal text (whole ns: at most six decimals)."""
    return f"{offset_ns / 1e6:.6f}".rstrip("0").rstrip(".")


def convert_back_options(offset_ns: int, camera_poses: str) -> str:
    """The convert options that read an export of the scene back as the pose set it wrote."""
    return f"--vehicle-pose-time-offset-ms {offset_ms_text(offset_ns)}" + (
        "" if camera_poses == "merged" else f" --camera-poses {camera_poses}")


def readme_note(offset_ns: int, camera_poses: str) -> str:
    """The export README's note: what camera_image holds, and the options that convert the export back exactly."""
    ms = offset_ms_text(offset_ns)
    merged = camera_poses == "merged"
    options = convert_back_options(offset_ns, camera_poses)
    return (("**camera_image** is a copy of the dataset's table (image bytes included) with the pose set's vehicle "
             "pose at every image whose pose_timestamp is a sample of its trajectory (the scene's images). "
             if merged else "")
            + f"vehicle_pose is timed at key.frame_timestamp_micros + {ms} ms, the scene's offset. Convert this "
            f"folder with `{options}` to get the pose set back exactly: the offset estimated from the written poses "
            "can differ from it.")


def write_export(out: Path, ctx: str, tables: dict[str, pa.Table], link_from: Path | None,
                 streamed: dict[str, Callable[[Path], Any]] | None = None, note: str | None = None) -> None:
    """Write the rewritten tables under `out` atomically, and the `streamed` ones through their writer (called with
    the file to write), and `note` into its README; symlink the context's other component files of `link_from`
    beside them (a complete v2 folder) unless it is None."""
    streamed = streamed or {}
    with atomic_directory(out) as tmp:
        if note:
            add_readme_note(tmp, note)
        for tag, table in tables.items():
            (tmp / tag).mkdir(parents=True)
            pq.write_table(table, tmp / tag / f"{ctx}.parquet")
        for tag, write in streamed.items():
            (tmp / tag).mkdir(parents=True)
            write(tmp / tag / f"{ctx}.parquet")
        if link_from is not None:
            for folder in sorted(link_from.iterdir()):
                f = folder / f"{ctx}.parquet"
                if folder.is_dir() and folder.name not in {*tables, *streamed} and f.is_file():
                    (tmp / folder.name).mkdir()
                    os.symlink(f.resolve(), tmp / folder.name / f.name)
