"""Options of the Waymo Open Dataset (v2 parquet) adapter: the common adapter options plus the Waymo ones.

`drivepose convert waymo ROOT --scene CONTEXT --out DIR [--cameras FRONT,SIDE_LEFT] [--frames 0:100]
[--lidars TOP,FRONT] [--camera-poses rig] [--vehicle-pose-time-offset-ms 50] ...`. No `from __future__ import
annotations` here: the CLI's `--option value` coercion reads the real field types.
"""
from dataclasses import dataclass, field
from typing import ClassVar, Literal

from ..common import CommonOptions


def _help(text: str) -> dict:
    return {"help": text}


@dataclass
class Config(CommonOptions):
    """Waymo Open Dataset v2: SOURCE holds the component folders (camera_image/, lidar/, vehicle_pose/ ...) or
    split folders (training/, validation/ ...) holding them; --scene is the context name. Frames are the segment's
    frame numbers (0..~198, in time order)."""

    adapter_name: ClassVar[str] = "waymo"

    lidars: list[str] | str | None = field(default="TOP", metadata=_help(
        "LiDARs to convert (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR), comma-separated; 'all' or unset = every "
        "calibrated one"))
    second_return: bool = field(default=False, metadata=_help("also convert the second return of each range image"))
    camera_poses: Literal["merged", "rig", "per_image"] = field(default="merged", metadata=_help(
        "'merged': each image's own vehicle pose (camera_image pose.transform at pose_timestamp) is a rig trajectory "
        "sample beside the vehicle_pose ones, so every camera frame's pose is its image pose @ extrinsic; 'rig': the "
        "vehicle_pose samples alone, cameras interpolated (images outside their time range are left out); "
        "'per_image': as 'rig', and the original pose set also keeps each image pose @ extrinsic as per-frame "
        "camera poses"))
    vehicle_pose_time_offset_ms: float | None = field(default=None, metadata=_help(
        "time of a frame's vehicle_pose after key.frame_timestamp_micros (the start of the TOP sweep); default: "
        "estimated from the images' own vehicle poses (50 ms, half the 100 ms sweep, when they cannot tell)"))
    moving_speed_mps: float = field(default=1.0, metadata=_help(
        "an object is moving (masked, its points removed) if its box's horizontal speed exceeds this in any "
        "frame of the scene"))
    split: str | None = field(default=None, metadata=_help(
        "split folder under SOURCE (training, validation, testing ...); default: the one holding the context"))
    export_source: str | None = field(default=None, metadata=_help(
        "export: the folder with the original component folders (default: the one recorded at conversion)"))
    export_link_unchanged: bool = field(default=True, metadata=_help(
        "export: symlink the context's other component files next to the rewritten ones (a complete v2 folder)"))

    def __post_init__(self):
        super().__post_init__()
        import math

        from drivepose.errors import ConfigError

        if self.camera_poses not in ("merged", "rig", "per_image"):
            raise ConfigError(f"camera_poses must be 'merged', 'rig' or 'per_image', got {self.camera_poses!r}",
                              "waymo config: camera_poses", "use --camera-poses merged, rig or per_image")
        if self.vehicle_pose_time_offset_ms is not None and not math.isfinite(self.vehicle_pose_time_offset_ms):
            raise ConfigError("vehicle_pose_time_offset_ms must be finite", "waymo config: vehicle_pose_time_offset_ms",
                              "give a number of milliseconds, e.g. 50")
        if not (math.isfinite(self.moving_speed_mps) and self.moving_speed_mps >= 0):
            raise ConfigError(f"moving_speed_mps must be >= 0, got {self.moving_speed_mps!r}",
                              "waymo config: moving_speed_mps", "use a speed >= 0 in m/s, e.g. 0.5")
