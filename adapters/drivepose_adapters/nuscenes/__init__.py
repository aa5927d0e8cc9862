"""nuScenes adapter: `drivepose convert nuscenes DATAROOT --scene scene-0061 --out DIR [--version v1.0-mini]`.

`NuScenesAdapter(Config()).convert(dataroot, scene, out, progress)` writes a scene (format v1) from the JSON tables
(no devkit needed); `export` writes a pose set back to ego_pose.json / calibrated_sensor.json. See docs/adapters.md.
"""
from .adapter import NuScenesAdapter
from .config import Config

__all__ = ["NuScenesAdapter", "Config"]
