"""`WaymoAdapter`: a Waymo Open Dataset v2 context -> drivepose scene, and a pose set -> v2 vehicle_pose /
camera_calibration parquet.

Poses, as decided for drivepose (docs/adapters.md, section Waymo):
- Rig frame = the Waymo vehicle frame. The rig trajectory samples are `vehicle_pose` (world_from_vehicle, one per
  frame), timed at `key.frame_timestamp_micros + vehicle_pose_time_offset_ms` (50 ms by default): the frame pose is
  "roughly mid-frame", while the key is the start of the TOP sweep. These are the poses that `export` can write back,
  so export -> convert is an exact round trip.
- Extrinsics: `camera_calibration` (camera -> vehicle, x-forward camera axes, turned into OpenCV axes) and
  `lidar_calibration` (LiDAR -> vehicle). The LiDAR TOP is the reference sensor.
- Each camera image's own `pose.transform` (vehicle -> world at `pose_timestamp`): the camera frame's timestamp is
  `pose_timestamp`; with `camera_poses=per_image` the original pose set keeps image pose @ extrinsic as that camera's
  per-frame pose; with the default `rig` the images follow the rig and their poses only measure (scene metadata
  `waymo.image_pose_vs_rig`, printed) how far the rig model is from them.
- LiDAR scans are stored in the LiDAR frame at the frame's vehicle pose, rolling-scan compensated for the TOP LiDAR
  (per-pixel poses from `lidar_pose`), at the frame's rig-trajectory time.
"""
from __future__ import annotations

import io
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivepose.atomic import atomic_directory
from drivepose.config import config_to_dict
from drivepose.errors import ConfigError, DriveposeError
from drivepose.format.v1 import SceneWriter
from drivepose.geometry import se3
from drivepose.model import Boxes, PoseSet, Sensor, Trajectory
from drivepose.progress import Progress

from ..common import DynamicObjects, check_output, downscale_image, downscaled_sensor, make_subsequences, \
    prepare_export_dir, seconds_to_ns, select_cameras
from .config import Config

# Columns are the OpenCV camera axes (x right, y down, z forward) written in Waymo camera axes (x fwd, y left, z up).
T_WAYMO_FROM_OPENCV = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                                [0.0, 0.0, 0.0, 1.0]])
POINT_COLUMNS = ("x", "y", "z", "intensity", "elongation")
INTRINSICS = ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")


def lidar_sensor_name(laser: str) -> str:
    """Scene sensor name of a Waymo LiDAR (prefixed: camera and LiDAR names overlap, e.g. FRONT)."""
    return f"LIDAR_{laser}"


def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if len(x) == 0:
        return {"median": 0.0, "max": 0.0}
    return {"median": float(np.median(x)), "max": float(np.max(x))}


def _decode(data: Any, size: tuple[int, int], where: str):
    """The decoded image (PIL RGB) of encoded bytes; one error naming the row if truncated, corrupt or mis-sized."""
    from PIL import Image, UnidentifiedImageError

    if not isinstance(data, (bytes, bytearray)) or len(data) == 0:
        raise DriveposeError("image is missing (null or empty)", where, "re-download camera_image")
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            rgb = im.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError) as e:
        raise DriveposeError(f"corrupt or truncated image: {e}", where, "re-download camera_image") from None
    if rgb.size != tuple(size):
        raise DriveposeError(f"image is {rgb.size[0]}x{rgb.size[1]} px, the calibration says {size[0]}x{size[1]}",
                             where, "check camera_calibration and camera_image of this context")
    return rgb


class WaymoAdapter:
    """Waymo Open Dataset v2 (parquet components read with pyarrow); rig frame = the vehicle frame."""

    name = "waymo"
    Config = Config
    requires = {"pyarrow": "waymo"}

    def __init__(self, config: Config | None = None):
        self.config = config if config is not None else Config()

    def scenes(self, source: Path | None) -> list[str]:
        if source is None:
            return []
        from . import tables as tb

        return sorted({c for d in tb.component_dirs(Path(source)) for c in tb.contexts(d)})

    # --- convert -------------------------------------------------------------------------------------------
    def convert(self, source: Path | None, scene: str | None, out: Path, progress: Progress) -> Path:
        from . import range_image as rimg
        from . import tables as tb

        c = self.config
        where = "waymo config"
        cdir, ctx = tb.locate(source, scene, c.split)
        out = check_output(Path(out), c.overwrite)
        started = time.perf_counter()
        paths = {tag: tb.table_path(cdir, tag, ctx) for tag in tb.TAGS_REQUIRED}

        with progress.task(f"reading Waymo {ctx}", total=None):
            # --- frames and the rig trajectory (vehicle_pose)
            vp_path = paths["vehicle_pose"]
            vp = tb.filter_context(tb.read_table(vp_path, [tb.K_FRAME, tb.VEHICLE_TRANSFORM]), ctx)
            frames_us = tb.ints(vp, tb.K_FRAME, str(vp_path))
            V = tb.transforms(vp, tb.VEHICLE_TRANSFORM, str(vp_path))
            order = np.argsort(frames_us, kind="stable")
            frames_us, V = frames_us[order], V[order]
            if len(frames_us) == 0:
                raise DriveposeError(f"no frame of context {ctx}", str(vp_path), "re-download vehicle_pose")
            if (np.diff(frames_us) == 0).any():
                dup = int(frames_us[np.flatnonzero(np.diff(frames_us) == 0)[0]])
                raise DriveposeError(f"frame {dup} appears twice", str(vp_path), "re-download vehicle_pose")
            n = len(frames_us)
            start, end = c.frame_range()
            end = n if end is None else min(end, n)
            if start >= end:
                raise DriveposeError(f"frames {c.frames!r} selects none of the context's {n} frames",
                                     f"{where}: frames", f"use frame numbers in 0..{n - 1}")
            selected = np.arange(start, end)
            offset_ns = int(round(c.vehicle_pose_time_offset_ms * 1e6))
            frame_ns = frames_us * 1000 + offset_ns
            # one frame beyond each end of the selection, so that the selected images lie inside the trajectory
            traj_idx = np.arange(max(start - 1, 0), min(end, n - 1) + 1)
            trajectory = Trajectory(frame_ns[traj_idx], V[traj_idx], where=f"{vp_path}: {tb.VEHICLE_TRANSFORM}")
            t_lo, t_hi = trajectory.start_ns, trajectory.end_ns

            # --- cameras: calibration, then the per-image poses (no image bytes yet)
            cc_path = paths["camera_calibration"]
            cc = tb.filter_context(tb.read_table(
                cc_path, [tb.K_CAMERA, tb.CAMERA_EXTRINSIC, f"{tb.CC}.width", f"{tb.CC}.height",
                          *(f"{tb.CC}.intrinsic.{k}" for k in INTRINSICS)],
                optional=[f"{tb.CC}.rolling_shutter_direction"]), ctx)
            cam_ids = tb.ints(cc, tb.K_CAMERA, str(cc_path), tb.CAMERA_NAMES)
            extrinsic_cam = tb.transforms(cc, tb.CAMERA_EXTRINSIC, str(cc_path))
            intr = {k: tb.floats(cc, f"{tb.CC}.intrinsic.{k}") for k in INTRINSICS}
            widths, heights = tb.floats(cc, f"{tb.CC}.width"), tb.floats(cc, f"{tb.CC}.height")
            rs = tb.floats(cc, f"{tb.CC}.rolling_shutter_direction") \
                if f"{tb.CC}.rolling_shutter_direction" in cc.column_names else np.full(len(cam_ids), np.nan)
            calib = {}
            for r, cid in enumerate(cam_ids):
                name = tb.CAMERA_NAMES.get(int(cid), f"CAMERA_{int(cid)}")
                f_u, f_v, c_u, c_v = (intr[k][r] for k in ("f_u", "f_v", "c_u", "c_v"))
                if not np.isfinite([f_u, f_v, c_u, c_v, widths[r], heights[r]]).all() or widths[r] < 1:
                    raise DriveposeError(f"camera {name}: intrinsics or size missing", str(cc_path),
                                         "re-download camera_calibration")
                K = np.array([[f_u, 0.0, c_u], [0.0, f_v, c_v], [0.0, 0.0, 1.0]])
                distortion = {k: (0.0 if not np.isfinite(intr[k][r]) else float(intr[k][r]))
                              for k in ("k1", "k2", "p1", "p2", "k3")}
                calib[name] = dict(id=int(cid), K=K, distortion=distortion, width=int(widths[r]),
                                   height=int(heights[r]), T_vehicle_from_camera=extrinsic_cam[r],
                                   rolling_shutter=tb.ROLLING_SHUTTER.get(int(rs[r]), "UNKNOWN")
                                   if np.isfinite(rs[r]) else None)
            available = [tb.CAMERA_NAMES.get(int(i), f"CAMERA_{int(i)}") for i in sorted(set(cam_ids.tolist()))]
            names = select_cameras(c.cameras, available, available, where=f"{where}: cameras")

            ci_path = paths["camera_image"]
            pose_col, pose_t_col = f"{tb.CI}.pose.transform", f"{tb.CI}.pose_timestamp"
            rs_cols = [f"{tb.CI}.rolling_shutter_params.camera_trigger_time",
                       f"{tb.CI}.rolling_shutter_params.camera_readout_done_time"]
            ci = tb.filter_context(tb.read_table(ci_path, [tb.K_FRAME, tb.K_CAMERA, pose_col, pose_t_col],
                                                 optional=rs_cols), ctx)
            ci_frame = tb.ints(ci, tb.K_FRAME, str(ci_path))
            ci_cam = tb.ints(ci, tb.K_CAMERA, str(ci_path), tb.CAMERA_NAMES)
            ci_pose = tb.transforms(ci, pose_col, str(ci_path))
            ci_t = tb.column(ci, pose_t_col)
            readout = (tb.floats(ci, rs_cols[1]) - tb.floats(ci, rs_cols[0])) if all(
                col in ci.column_names for col in rs_cols) else np.full(len(ci_frame), np.nan)
            wanted = set(frames_us[selected].tolist())
            images, dropped = {}, {}
            frame_index = {int(f): i for i, f in enumerate(frames_us)}
            for name in names:
                rows = [r for r in np.flatnonzero(ci_cam == calib[name]["id"]) if int(ci_frame[r]) in wanted]
                rows.sort(key=lambda r: int(ci_frame[r]))
                missing = sorted(wanted - {int(ci_frame[r]) for r in rows})
                if missing:
                    raise DriveposeError(f"camera {name} has no image of frame {missing[0]}", str(ci_path),
                                         "re-download camera_image or select other frames (--frames)")
                ns = np.array([seconds_to_ns(ci_t[r], f"{ci_path}: frame {int(ci_frame[r])}, camera {name}: "
                                             "pose_timestamp") for r in rows], dtype=np.int64)
                if len(ns) > 1 and not (np.diff(ns) > 0).all():
                    k = int(np.argmax(np.diff(ns) <= 0)) + 1
                    raise DriveposeError(f"camera {name}: pose_timestamp does not increase at frame "
                                         f"{int(ci_frame[rows[k]])}", str(ci_path), "re-download camera_image")
                inside = (ns >= t_lo) & (ns <= t_hi)
                dropped[name] = [frame_index[int(ci_frame[r])] for r, ok in zip(rows, inside) if not ok]
                rows = [r for r, ok in zip(rows, inside) if ok]
                if not rows:
                    raise DriveposeError(f"no selected image of camera {name} lies inside the vehicle_pose time "
                                         "range", str(ci_path), "select more frames (--frames)")
                images[name] = dict(rows=rows, frames_us=ci_frame[rows], ns=ns[inside], pose=ci_pose[rows],
                                    readout_s=readout[rows])

            # --- LiDARs
            lc_path = paths["lidar_calibration"]
            lc = tb.filter_context(tb.read_table(
                lc_path, [tb.K_LASER, f"{tb.LC}.extrinsic.transform", f"{tb.LC}.beam_inclination.min",
                          f"{tb.LC}.beam_inclination.max"], optional=[f"{tb.LC}.beam_inclination.values"]), ctx)
            laser_ids = tb.ints(lc, tb.K_LASER, str(lc_path), tb.LASER_NAMES)
            E_all = tb.transforms(lc, f"{tb.LC}.extrinsic.transform", str(lc_path))
            incl_min, incl_max = tb.floats(lc, f"{tb.LC}.beam_inclination.min"), \
                tb.floats(lc, f"{tb.LC}.beam_inclination.max")
            incl_values = tb.column(lc, f"{tb.LC}.beam_inclination.values") \
                if f"{tb.LC}.beam_inclination.values" in lc.column_names else [None] * len(laser_ids)
            lasers = {}
            for r, lid in enumerate(laser_ids):
                laser = tb.LASER_NAMES.get(int(lid), f"LASER_{int(lid)}")
                lasers[laser] = dict(id=int(lid), E=E_all[r], values=incl_values[r], min=incl_min[r], max=incl_max[r])
            laser_order = [tb.LASER_NAMES.get(int(i), f"LASER_{int(i)}") for i in sorted(set(laser_ids.tolist()))]
            requested = c.lidars
            if isinstance(requested, str) and requested.strip().lower() in ("all", "*"):
                requested = None
            if isinstance(requested, str) and requested.strip().lower() in ("", "none"):
                requested = []
            if requested is None:
                lidar_names = laser_order
            else:
                items = [s.strip() for s in requested.split(",")] if isinstance(requested, str) else list(requested)
                lidar_names = [s.strip().upper() for s in items if s.strip()]
                lidar_names = [s[len("LIDAR_"):] if s.startswith("LIDAR_") else s for s in lidar_names]
                for laser in lidar_names:
                    if laser not in laser_order:
                        raise DriveposeError(f"no LiDAR {laser!r} in lidar_calibration", f"{where}: lidars",
                                             f"choose among {', '.join(laser_order)} (or 'all')")
                lidar_names = list(dict.fromkeys(lidar_names))
            if not lidar_names and not names:
                raise ConfigError("no camera and no LiDAR selected", where, "select some with --cameras / --lidars")
            lidar_reader = pose_reader = None
            if lidar_names:
                lidar_reader = tb.RowReader(paths["lidar"], [tb.K_FRAME, tb.K_LASER], [None, tb.LASER_NAMES], ctx)
                for laser in lidar_names:
                    for i in selected:
                        if (int(frames_us[i]), lasers[laser]["id"]) not in lidar_reader:
                            raise DriveposeError(f"no {laser} range image for frame {int(frames_us[i])}",
                                                 str(paths["lidar"]), "re-download lidar or select other frames")
                if "TOP" in lidar_names:
                    lp_path = tb.table_path(cdir, "lidar_pose", ctx, required=False)
                    if lp_path is None:
                        raise DriveposeError(f"missing table 'lidar_pose' for context {ctx} (per-pixel poses of the "
                                             "TOP LiDAR, its rolling-scan compensation)",
                                             str(cdir / "lidar_pose" / f"{ctx}.parquet"),
                                             "download the lidar_pose component, or convert without TOP (--lidars)")
                    pose_reader = tb.RowReader(lp_path, [tb.K_FRAME, tb.K_LASER], [None, tb.LASER_NAMES], ctx)
                    for i in selected:
                        if (int(frames_us[i]), lasers["TOP"]["id"]) not in pose_reader:
                            raise DriveposeError(f"no TOP per-pixel pose for frame {int(frames_us[i])}", str(lp_path),
                                                 "re-download lidar_pose")

            # --- boxes (vehicle frame of each frame's pose -> world)
            boxes, box_info = self._boxes(cdir, ctx, frames_us, V, frame_ns, traj_idx)

        # --- the original pose set
        extrinsics = {name: calib[name]["T_vehicle_from_camera"] @ T_WAYMO_FROM_OPENCV for name in names}
        for laser in lidar_names:
            extrinsics[lidar_sensor_name(laser)] = lasers[laser]["E"]
        reference = lidar_sensor_name(lidar_names[0]) if lidar_names else names[0]
        per_image = {name: Trajectory(images[name]["ns"], images[name]["pose"] @ extrinsics[name],
                                      where=f"{ci_path}: {pose_col}") for name in names}
        original = PoseSet(
            "original", reference, extrinsics, trajectory,
            per_image if c.camera_poses == "per_image" else {},
            metadata={"source": f"Waymo v2 {ctx}: vehicle_pose at frame time + {c.vehicle_pose_time_offset_ms} ms; "
                                "extrinsics from camera_calibration (OpenCV axes) and lidar_calibration"
                                + ("; per-image camera poses from camera_image" if c.camera_poses == "per_image"
                                   else "")})
        vs_rig = {}
        for name in names:
            rot, trans = se3.relative_error(trajectory.at(images[name]["ns"]) @ extrinsics[name],
                                            per_image[name].T_world_from_x)
            vs_rig[name] = {"frames": int(len(images[name]["ns"])), "rotation_deg": _stats(rot),
                            "translation_cm": _stats(np.asarray(trans) * 100.0)}
        dynamic = DynamicObjects(boxes, c.dynamic_mask_margin_m)
        source_info = {"adapter": "waymo", "root": str(Path(source).resolve()), "component_dir": str(cdir.resolve()),
                       "context": ctx, "config": config_to_dict(c)}
        lidar_ns = frame_ns[selected]
        factor = c.downscale
        incl_cache: dict[tuple[str, int], np.ndarray] = {}

        with SceneWriter(out, name=f"waymo-{ctx}", reference_sensor=reference, overwrite=c.overwrite,
                         source=source_info) as w:
            w.add_pose_set(original)
            if len(boxes):
                w.set_boxes(boxes)
            lidar_stats = {}
            T_wl = {}
            for laser in lidar_names:
                sname = lidar_sensor_name(laser)
                w.add_sensor(Sensor(sname, "lidar", point_columns=POINT_COLUMNS), lidar_ns)
                T_wl[laser] = original.T_world_from_sensor(sname, lidar_ns)
                lidar_stats[sname] = {"points": 0, "dynamic_points_removed": 0}
            ri_cols = [f"{tb.L}.range_image_return1.values", f"{tb.L}.range_image_return1.shape"]
            if c.second_return:
                ri_cols += [f"{tb.L}.range_image_return2.values", f"{tb.L}.range_image_return2.shape"]
            if lidar_names:
                tb.check_columns(paths["lidar"], ri_cols)
            pose_cols = [f"{tb.LP}.range_image_return1.values", f"{tb.LP}.range_image_return1.shape"]
            with progress.task("LiDAR", total=len(selected) * len(lidar_names)) as task:
                for j, i in enumerate(selected):
                    for laser in lidar_names:
                        info = lasers[laser]
                        key = (int(frames_us[i]), info["id"])
                        here = f"{paths['lidar']}: frame {key[0]}, laser {laser}"
                        row = lidar_reader.row(key, ri_cols)
                        pixel_pose = None
                        if laser == "TOP":
                            prow = pose_reader.row(key, pose_cols)
                            pixel_pose = tb.range_image(prow, f"{tb.LP}.range_image_return1", 6,
                                                        f"{pose_reader.path}: frame {key[0]}, laser TOP")
                        parts = []
                        for ret in ("return1", "return2") if c.second_return else ("return1",):
                            ri = tb.range_image(row, f"{tb.L}.range_image_{ret}", 4, f"{here}, {ret}")
                            if pixel_pose is not None and pixel_pose.shape[:2] != ri.shape[:2]:
                                raise DriveposeError(f"per-pixel pose is {pixel_pose.shape[:2]}, the range image "
                                                     f"{ri.shape[:2]}", f"{pose_reader.path}: frame {key[0]}",
                                                     "re-download lidar_pose")
                            if (laser, ri.shape[0]) not in incl_cache:
                                incl_cache[(laser, ri.shape[0])] = rimg.beam_inclinations(
                                    ri.shape[0], info["values"], info["min"], info["max"],
                                    f"{lc_path}: laser {laser}")
                            p, feat, _ = rimg.range_image_to_points(
                                ri, info["E"], incl_cache[(laser, ri.shape[0])], pixel_pose,
                                V[i] if pixel_pose is not None else None)
                            parts.append(np.column_stack([p, feat[:, 0], feat[:, 1]]))
                        pts = np.concatenate(parts)
                        sname = lidar_sensor_name(laser)
                        lidar_stats[sname]["points"] += len(pts)
                        if c.remove_dynamic_points and dynamic.active:
                            kept = dynamic.filter(pts, T_wl[laser][j], int(lidar_ns[j]))
                            lidar_stats[sname]["dynamic_points_removed"] += len(pts) - len(kept)
                            pts = kept
                        w.write_points(sname, j, pts)
                        task.advance(1)

            camera_stats = {}
            image_reader = tb.RowReader(ci_path, [tb.K_FRAME, tb.K_CAMERA], [None, tb.CAMERA_NAMES], ctx) \
                if names else None
            use_masks = bool(c.masks and dynamic.active)
            sensors, T_wc, masked, jobs = {}, {}, {}, []
            for name in names:
                cal, img = calib[name], images[name]
                native = Sensor(name, "camera", cal["width"], cal["height"], cal["K"], "opencv", cal["distortion"])
                sensors[name] = downscaled_sensor(native, factor)
                w.add_sensor(sensors[name], img["ns"], data_ext=".jpg" if factor == 1 else ".png")
                T_wc[name] = original.T_world_from_sensor(name, img["ns"])
                masked[name] = 0
                for j, frame in enumerate(img["frames_us"]):
                    key = (int(frame), cal["id"])
                    if key not in image_reader:
                        raise DriveposeError(f"no image of camera {name} for frame {int(frame)}", str(ci_path),
                                             "re-download camera_image")
                    jobs.append((image_reader.index[key], name, j, key))
            # in file order: each row group of the (large) camera_image file is read once
            with progress.task("cameras", total=len(jobs)) as task:
                for _, name, j, key in sorted(jobs):
                    cal = calib[name]
                    here = f"{ci_path}: frame {key[0]}, camera {name}"
                    data = image_reader.row(key, [f"{tb.CI}.image"])[f"{tb.CI}.image"].as_py()
                    rgb = _decode(data, (cal["width"], cal["height"]), here)
                    if factor == 1:
                        w.frame_path(name, j).write_bytes(bytes(data))
                    else:
                        w.write_image(name, j, downscale_image(rgb, factor))
                    if use_masks:
                        m = dynamic.mask(sensors[name], T_wc[name][j], int(images[name]["ns"][j]))
                        masked[name] += int(m.sum())
                        w.write_mask(name, j, m)
                    task.advance(1)
            for name in names:
                n_img = len(images[name]["rows"])
                camera_stats[name] = {"frames": n_img, "masks": use_masks,
                                      "masked_fraction": masked[name] / max(1, n_img * sensors[name].width
                                                                            * sensors[name].height)}

            reference_ns = lidar_ns if lidar_names else images[names[0]]["ns"]
            subs, sub_info = make_subsequences(c, "waymo", original, reference_ns, progress)
            w.set_subsequences(subs)
            w.metadata["waymo"] = {
                "context": ctx,
                "split": cdir.name if cdir != Path(source) else None,
                "rig_frame": "vehicle (Waymo vehicle frame: x forward, y left, z up, origin at the rear axle)",
                "trajectory": f"vehicle_pose (world_from_vehicle) at key.frame_timestamp_micros + "
                              f"{c.vehicle_pose_time_offset_ms} ms",
                "camera_poses": c.camera_poses,
                "camera_timestamps": "camera_image pose_timestamp",
                "image_pose_vs_rig": vs_rig,
                "image_pose_vs_rig_note": "rig-model camera pose (trajectory at pose_timestamp @ extrinsic) vs the "
                                          "image's own pose.transform @ extrinsic: rotation deg, translation cm",
                "cameras": {name: {"id": calib[name]["id"], "rolling_shutter_direction": calib[name]["rolling_shutter"],
                                   "readout_s_median": float(np.nanmedian(images[name]["readout_s"]))
                                   if np.isfinite(images[name]["readout_s"]).any() else None,
                                   "dropped_frames": dropped[name]} for name in names},
                "lidars": {lidar_sensor_name(laser): {"id": lasers[laser]["id"],
                                                      "rolling_scan_compensated": laser == "TOP",
                                                      "returns": 2 if c.second_return else 1,
                                                      **lidar_stats[lidar_sensor_name(laser)]}
                           for laser in lidar_names},
                "frames": {"selected": [int(start), int(end)], "frame_timestamp_micros": frames_us[selected].tolist()},
                "dynamic": {**box_info, "margin_m": c.dynamic_mask_margin_m, "moving_speed_mps": c.moving_speed_mps,
                            "cameras": camera_stats},
                "images": "JPEG bytes of camera_image written as files" if factor == 1 else f"downscaled x{factor}",
                "subsequences": sub_info,
            }
        seconds = time.perf_counter() - started
        progress.log(f"waymo {ctx}: {len(selected)} frames, {len(names)} cameras, {len(lidar_names)} LiDARs in "
                     f"{seconds:.1f} s; image poses vs the rig model (median (max)): "
                     + ", ".join(f"{name} {v['rotation_deg']['median']:.3f}° / {v['translation_cm']['median']:.2f} cm "
                                 f"({v['rotation_deg']['max']:.3f}° / {v['translation_cm']['max']:.2f} cm)"
                                 for name, v in vs_rig.items()))
        for name, frames in dropped.items():
            if frames:
                progress.log(f"waymo {ctx}: {name} images of frames {frames} lie outside the vehicle_pose time range "
                             "and were left out")
        return out

    def _boxes(self, cdir: Path, ctx: str, frames_us: np.ndarray, V: np.ndarray, frame_ns: np.ndarray,
               traj_idx: np.ndarray) -> tuple[Boxes, dict[str, Any]]:
        """lidar_box rows of the trajectory's frames as world-frame `Boxes`; moving = horizontal speed above
        `moving_speed_mps` in any of those frames."""
        from . import tables as tb

        path = tb.table_path(cdir, "lidar_box", ctx, required=False)
        if path is None:
            return Boxes.empty(), {"note": "no lidar_box table: no dynamic masks, no point removal"}
        cols = [tb.K_FRAME, tb.K_OBJECT] + [f"{tb.LB}.box.{k}" for k in
                                            ("center.x", "center.y", "center.z", "size.x", "size.y", "size.z",
                                             "heading")]
        table = tb.filter_context(tb.read_table(path, cols, optional=[f"{tb.LB}.type", f"{tb.LB}.speed.x",
                                                                      f"{tb.LB}.speed.y"]), ctx)
        frame = tb.ints(table, tb.K_FRAME, str(path))
        index = {int(f): i for i, f in enumerate(frames_us)}
        in_range = set(int(f) for f in frames_us[traj_idx])
        rows = np.array([int(f) in in_range for f in frame], bool)
        table = table.filter(rows)
        frame = frame[rows]
        if table.num_rows == 0:
            return Boxes.empty(), {"boxes": 0, "instances": 0, "moving_instances": 0}
        object_ids = [str(v) for v in tb.column(table, tb.K_OBJECT)]
        g = {k: tb.floats(table, f"{tb.LB}.box.{k}") for k in
             ("center.x", "center.y", "center.z", "size.x", "size.y", "size.z", "heading")}
        speed = np.hypot(tb.floats(table, f"{tb.LB}.speed.x"), tb.floats(table, f"{tb.LB}.speed.y")) \
            if f"{tb.LB}.speed.x" in table.column_names else np.full(table.num_rows, np.inf)
        types = tb.ints(table, f"{tb.LB}.type", str(path)) if f"{tb.LB}.type" in table.column_names \
            else np.zeros(table.num_rows, np.int64)
        uniq = sorted(set(object_ids))
        inst = np.array([uniq.index(o) for o in object_ids], np.int64) if len(uniq) < 2000 else \
            np.searchsorted(np.array(uniq), np.array(object_ids))
        moving_inst = {int(k) for k, s in zip(inst, speed) if np.isfinite(s) and s > self.config.moving_speed_mps}
        heading = g["heading"]
        R = np.zeros((len(heading), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = (np.cos(heading), -np.sin(heading),
                                                                      np.sin(heading), np.cos(heading), 1.0)
        T_vehicle_from_box = se3.make(R, np.stack([g["center.x"], g["center.y"], g["center.z"]], axis=1))
        fi = np.array([index[int(f)] for f in frame])
        boxes = Boxes(frame_ns[fi].astype(np.int64), inst, V[fi] @ T_vehicle_from_box,
                      np.stack([g["size.x"], g["size.y"], g["size.z"]], axis=1),
                      np.array([int(k) in moving_inst for k in inst], bool),
                      np.array([tb.BOX_TYPES.get(int(t), "unknown") for t in types], dtype=str))
        finite = np.isfinite(boxes.T_world_from_box).all(axis=(1, 2)) & np.isfinite(boxes.size_lwh).all(axis=1)
        boxes = boxes.select(finite)
        # one row per (instance, time): a duplicated label keeps its first row
        _, first = np.unique(np.stack([boxes.instance_ids, boxes.timestamps_ns], axis=1), axis=0, return_index=True)
        boxes = boxes.select(np.sort(first))
        return boxes, {"boxes": len(boxes), "instances": len(uniq), "moving_instances": len(moving_inst),
                       "object_ids": uniq if len(uniq) <= 200 else None}

    # --- export --------------------------------------------------------------------------------------------
    def export(self, scene: Any, pose_set: Any, out: Path, progress: Progress) -> Path:
        """Write `pose_set` back as Waymo v2 `vehicle_pose/<context>.parquet` and
        `camera_calibration/<context>.parquet` under `out` (same schema as read).

        vehicle_pose: every frame whose pose time (key.frame_timestamp_micros + the scene's
        vehicle_pose_time_offset_ms) is inside the pose set's trajectory gets T_world_from_rig at that time; the
        other frames keep their values. camera_calibration: the extrinsic of every camera of the pose set (OpenCV
        axes turned back into Waymo's). lidar_calibration is not written: a pose set that moved the reference LiDAR
        is re-expressed (vehicle poses and camera extrinsics) so every sensor keeps its world pose. With
        `export_link_unchanged` the context's other component files are symlinked, so `out` converts again.
        """
        import pyarrow.parquet as pq

        from drivepose.format.v1 import Scene, open_scene

        from . import tables as tb

        scene = scene if isinstance(scene, Scene) else open_scene(scene)
        ps = scene.pose_set(pose_set) if isinstance(pose_set, str) else pose_set
        src = scene.meta.get("source") or {}
        if src.get("adapter") != "waymo":
            raise DriveposeError(f"scene was converted by {src.get('adapter')!r}, not waymo", str(scene.path),
                                 "export it with its own dataset's format")
        ctx = str(src.get("context", ""))
        if self.config.export_source:
            cdir, ctx = tb.locate(Path(self.config.export_source), ctx, None)
        else:
            cdir = Path(src.get("component_dir", ""))
            if not cdir.is_dir():
                raise DriveposeError("the original Waymo folder is not there", str(cdir),
                                     "pass it with --set export_source=/path/to/waymo_v2")
        conversion = src.get("config") or {}
        offset_ns = int(round(float(conversion.get("vehicle_pose_time_offset_ms", 50.0)) * 1e6))
        vp_path = tb.table_path(cdir, "vehicle_pose", ctx)
        cc_path = tb.table_path(cdir, "camera_calibration", ctx)
        lc_path = tb.table_path(cdir, "lidar_calibration", ctx)
        out = Path(out)
        prepare_export_dir(out)

        # gauge: lidar_calibration is kept, so the reference LiDAR's change moves into the poses
        lc = tb.filter_context(tb.read_table(lc_path, [tb.K_LASER, f"{tb.LC}.extrinsic.transform"]), ctx)
        E_orig = {lidar_sensor_name(tb.LASER_NAMES.get(int(i), f"LASER_{int(i)}")): E for i, E in
                  zip(tb.ints(lc, tb.K_LASER, str(lc_path), tb.LASER_NAMES),
                      tb.transforms(lc, f"{tb.LC}.extrinsic.transform", str(lc_path)))}
        G = np.eye(4)  # T_new_vehicle_from_old... : T_world_from_vehicle_written = T_world_from_rig @ G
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
        if ps.sensor_trajectories:
            progress.log(f"waymo export: per-frame poses of {sorted(ps.sensor_trajectories)} are not written "
                         "(camera_image is not rewritten); the rig extrinsics and trajectory are")

        with progress.task(f"exporting Waymo {ctx}", total=2):
            vp = tb.read_full(vp_path)
            tb.check_columns(vp_path, [tb.K_FRAME, tb.VEHICLE_TRANSFORM])
            ours = self._context_rows(vp, ctx)
            t = tb.ints(vp, tb.K_FRAME, str(vp_path)) * 1000 + offset_ns
            traj = ps.trajectory
            replace = ours & (t >= traj.start_ns) & (t <= traj.end_ns)
            V = tb.transforms(vp, tb.VEHICLE_TRANSFORM, str(vp_path))
            if replace.any():
                V[replace] = ps.T_world_from_rig(t[replace]) @ G
            i = vp.schema.get_field_index(tb.VEHICLE_TRANSFORM)
            vp = vp.set_column(i, vp.schema.field(i), tb.transforms_array(V, vp.schema.field(i)))

            cc = tb.read_full(cc_path)
            tb.check_columns(cc_path, [tb.K_CAMERA, tb.CAMERA_EXTRINSIC])
            ours = self._context_rows(cc, ctx)
            cam = tb.ints(cc, tb.K_CAMERA, str(cc_path), tb.CAMERA_NAMES)
            X = tb.transforms(cc, tb.CAMERA_EXTRINSIC, str(cc_path))
            cameras_written = []
            for r, cid in enumerate(cam):
                name = tb.CAMERA_NAMES.get(int(cid), f"CAMERA_{int(cid)}")
                if ours[r] and name in ps.extrinsics:
                    X[r] = G_inv @ ps.extrinsics[name] @ se3.inverse(T_WAYMO_FROM_OPENCV)
                    cameras_written.append(name)
            i = cc.schema.get_field_index(tb.CAMERA_EXTRINSIC)
            cc = cc.set_column(i, cc.schema.field(i), tb.transforms_array(X, cc.schema.field(i)))

            with atomic_directory(out) as tmp:
                for tag, table in (("vehicle_pose", vp), ("camera_calibration", cc)):
                    (tmp / tag).mkdir(parents=True)
                    pq.write_table(table, tmp / tag / f"{ctx}.parquet")
                if self.config.export_link_unchanged:
                    for folder in sorted(cdir.iterdir()):
                        f = folder / f"{ctx}.parquet"
                        if folder.is_dir() and folder.name not in ("vehicle_pose", "camera_calibration") \
                                and f.is_file():
                            (tmp / folder.name).mkdir()
                            os.symlink(f.resolve(), tmp / folder.name / f.name)
        progress.log(f"waymo export: pose set {ps.name!r} -> vehicle_pose ({int(replace.sum())} frames) and "
                     f"camera_calibration ({', '.join(cameras_written) or 'no camera'}) under {out}")
        return out

    @staticmethod
    def _context_rows(table, ctx: str) -> np.ndarray:
        from . import tables as tb

        if tb.K_CONTEXT not in table.column_names:
            return np.ones(table.num_rows, bool)
        return np.array([str(v) == ctx for v in table.column(tb.K_CONTEXT).to_pylist()], bool)
