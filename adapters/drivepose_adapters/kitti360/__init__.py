"""KITTI-360 adapter: `drivepose convert kitti360 ROOT --scene 2013_05_28_drive_0000_sync --out DIR`.

`Kitti360Adapter(Config()).convert(root, sequence, out, progress)` writes a scene (format v1); `export` writes a pose
set back to KITTI-360's poses.txt, cam0_to_world.txt and calibration files. See docs/adapters.md.
"""
from .adapter import Kitti360Adapter
from .config import Config

__all__ = ["Kitti360Adapter", "Config"]
