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

import time
from pathlib import Path
from typing import Any

from drivepose.format.v1 import SceneWriter
from drivepose.model import PoseSet
from drivepose.progress import Progress

from ..common import DynamicObjects, check_output, make_subsequences, prepare_export_dir
from .config import Config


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

    def convert(self, source: Path | None, scene: str | None, out: Path, progress: Progress) -> Path:
        """Read the context's tables, build the original pose set, write the scene; log what was converted."""
        from . import convert_steps as steps
        from . import tables as tb

        c = self.config
        cdir, ctx = tb.locate(source, scene, c.split)
        out = check_output(Path(out), c.overwrite)
        started = time.perf_counter()
        paths = {tag: tb.table_path(cdir, tag, ctx) for tag in tb.TAGS_REQUIRED}
        with progress.task(f"reading Waymo {ctx}", total=None):
            frames = steps.read_frames(c, paths["vehicle_pose"], ctx)
            cameras = steps.read_cameras(c, paths, ctx, frames)
            lidars = steps.read_lidars(c, cdir, paths, ctx, frames, cameras.names)
            boxes, box_info = steps.read_boxes(cdir, ctx, frames, c.moving_speed_mps)
        original, per_image = steps.original_pose_set(c, ctx, frames, cameras, lidars)
        vs_rig = steps.image_poses_vs_rig(original, per_image, cameras)
        dynamic = DynamicObjects(boxes, c.dynamic_mask_margin_m)
        with SceneWriter(out, name=f"waymo-{ctx}", reference_sensor=original.reference_sensor,
                         overwrite=c.overwrite, source=steps.source_record(c, source, cdir, ctx)) as w:
            w.add_pose_set(original)
            if len(boxes):
                w.set_boxes(boxes)
            lidar_stats = steps.write_lidar_frames(w, c, paths["lidar"], frames, lidars, original, dynamic, progress)
            camera_stats = steps.write_camera_frames(w, c, ctx, cameras, original, dynamic, progress)
            reference_ns = frames.selected_ns if lidars.names else cameras.images[cameras.names[0]]["ns"]
            subs, sub_info = make_subsequences(c, "waymo", original, reference_ns, progress)
            w.set_subsequences(subs)
            w.metadata["waymo"] = steps.scene_metadata(c, source, cdir, ctx, frames, cameras, lidars, vs_rig,
                                                       lidar_stats, camera_stats, box_info, sub_info)
        steps.log_summary(progress, ctx, frames, cameras, lidars, vs_rig, time.perf_counter() - started)
        return out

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
        from drivepose.format.v1 import Scene, open_scene

        from . import export_steps as steps
        from . import tables as tb

        scene = scene if isinstance(scene, Scene) else open_scene(scene)
        ps: PoseSet = scene.pose_set(pose_set) if isinstance(pose_set, str) else pose_set
        cdir, ctx, offset_ns = steps.original_context(scene, self.config)
        vp_path, cc_path, lc_path = [tb.table_path(cdir, tag, ctx)
                                     for tag in ("vehicle_pose", "camera_calibration", "lidar_calibration")]
        out = Path(out)
        prepare_export_dir(out)
        G = steps.reference_gauge(lc_path, ctx, ps, progress)
        if ps.sensor_trajectories:
            progress.log(f"waymo export: per-frame poses of {sorted(ps.sensor_trajectories)} are not written "
                         "(camera_image is not rewritten); the rig extrinsics and trajectory are")
        with progress.task(f"exporting Waymo {ctx}", total=2):
            vp, frames_written = steps.rewrite_vehicle_pose(vp_path, ctx, ps, G, offset_ns)
            cc, cameras_written = steps.rewrite_camera_calibration(cc_path, ctx, ps, G)
            steps.write_export(out, ctx, {"vehicle_pose": vp, "camera_calibration": cc},
                               cdir if self.config.export_link_unchanged else None)
        progress.log(f"waymo export: pose set {ps.name!r} -> vehicle_pose ({frames_written} frames) and "
                     f"camera_calibration ({', '.join(cameras_written) or 'no camera'}) under {out}")
        return out
