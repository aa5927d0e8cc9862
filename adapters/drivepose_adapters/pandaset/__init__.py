"""PandaSet adapter: `drivepose convert pandaset ROOT --scene 001 --out DIR` and `drivepose export --format pandaset`.

Rig frame = the LiDAR's frame (PandaSet has no vehicle frame); see docs/adapters.md, section PandaSet.
"""
from .adapter import PandaSetAdapter
from .config import Config

__all__ = ["PandaSetAdapter", "Config"]
