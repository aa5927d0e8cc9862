"""Waymo Open Dataset v2 (parquet) adapter: `drivepose convert waymo ROOT --scene CONTEXT --out DIR` and
`drivepose export --format waymo`. Rig frame = the vehicle frame; see docs/adapters.md, section Waymo.
pyarrow is imported only when a scene is converted or exported.
"""
from .adapter import WaymoAdapter
from .config import Config

__all__ = ["WaymoAdapter", "Config"]
