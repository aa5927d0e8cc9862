"""Scene format on disk (see docs/format.md). `v1` is the current version."""
from .v1 import FORMAT_NAME, FORMAT_VERSION, Frame, Scene, SceneWriter, open_scene, read_pose_set, write_pose_set

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "Frame", "Scene", "SceneWriter", "open_scene", "read_pose_set",
           "write_pose_set"]
