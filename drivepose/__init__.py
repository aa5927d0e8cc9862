"""drivepose: refine and benchmark sensor poses and calibration of driving datasets with neural rendering.

Public API: `open_scene`, the model classes (`Sensor`, `PoseSet`, `Trajectory`, `Subsequence`, `Boxes`), and the
errors. Heavy libraries (torch, open3d, pycolmap) are imported only by the plugins that need them.
"""
__version__ = "0.1.0"

from .errors import DriveposeError


def open_scene(path):
    """Open and validate a scene directory; see `drivepose.format.v1.Scene`."""
    from .format import open_scene as _open

    return _open(path)


def __getattr__(name):
    # Model classes load on first use so `import drivepose` stays light.
    if name in ("Sensor", "PoseSet", "Trajectory", "Subsequence", "Boxes"):
        from . import model

        return getattr(model, name)
    if name in ("Scene", "SceneWriter"):
        from . import format as _format

        return getattr(_format, name)
    raise AttributeError(f"module 'drivepose' has no attribute {name!r}")


__all__ = ["open_scene", "DriveposeError", "Sensor", "PoseSet", "Trajectory", "Subsequence", "Boxes", "Scene",
           "SceneWriter", "__version__"]
