"""Options of the PandaSet adapter: the common adapter options plus the PandaSet ones.

`drivepose convert pandaset ROOT --scene 001 --out DIR [--cameras front_camera,left_camera] [--frames 0:40]
[--downscale 2] [--camera-poses rig] ...`. No `from __future__ import annotations` here: the CLI's
`--option value` coercion reads the real field types.
"""
from dataclasses import dataclass, field
from typing import ClassVar, Literal

from ..common import CommonOptions


def _help(text: str) -> dict:
    return {"help": text}


@dataclass
class Config(CommonOptions):
    """PandaSet: SOURCE is the dataset root (holding 001/, 002/ ...), --scene the sequence. Frames are the
    sequence's frame numbers (00..79); the rig frame is the LiDAR's (PandaSet has no vehicle frame)."""

    adapter_name: ClassVar[str] = "pandaset"

    camera_poses: Literal["per_frame", "rig"] = field(default="per_frame", metadata=_help(
        "'per_frame': every camera frame keeps its image's own pose (camera/<cam>/poses.json) as a per-frame pose "
        "beside the fixed rig (extrinsic averaged over frames), and frames beyond the LiDAR poses are kept; 'rig': "
        "cameras follow the fixed rig and frames beyond the LiDAR poses are left out"))
    lidar_device: int | None = field(default=None, metadata=_help(
        "keep the points of one LiDAR only: 0 = Pandar64 (mechanical 360°), 1 = PandarGT (front-facing); "
        "default both"))
    rig_outlier_sigma: float = field(default=3.0, metadata=_help(
        "per-frame camera extrinsics further than this many robust sigmas from the first estimate are left out "
        "of the average"))
    export_source: str | None = field(default=None, metadata=_help(
        "export: the original PandaSet root (default: the one recorded when the scene was converted)"))
    export_link_unchanged: bool = field(default=True, metadata=_help(
        "export: symlink every file it does not rewrite, so the output is a complete PandaSet sequence"))

    def __post_init__(self):
        super().__post_init__()
        from drivepose.errors import ConfigError

        if self.camera_poses not in ("per_frame", "rig"):
            raise ConfigError(f"camera_poses must be 'per_frame' or 'rig', got {self.camera_poses!r}",
                              "pandaset config: camera_poses", "use --camera-poses per_frame or --camera-poses rig")
        if self.lidar_device not in (None, 0, 1):
            raise ConfigError(f"lidar_device must be 0 (Pandar64), 1 (PandarGT) or unset, got {self.lidar_device!r}",
                              "pandaset config: lidar_device", "use --lidar-device 0 or 1, or leave it out")
        if not self.rig_outlier_sigma > 0:
            raise ConfigError(f"rig_outlier_sigma must be positive, got {self.rig_outlier_sigma!r}",
                              "pandaset config: rig_outlier_sigma", "use a positive number, e.g. 3")
