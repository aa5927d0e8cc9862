"""A hand-made scene whose LiDAR points have known pixels, for the projection, plot and view tests.

```python
from viz_scene import posed_scene
path, truth = posed_scene(tmp_path / "scene", distortion={"k1": -0.3})
```
`scene_helpers.make_scene` writes the scene (pose sets `original`, `ground_truth` = original, and `perturbed`:
camera extrinsic 0.5° / 5 cm off); each scan is then replaced by points placed, with the ground truth, at chosen
pixels and depths of `cam_0`'s image of the same frame. `truth[i]` holds those (u, v) and depths.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scene_helpers import make_scene

from drivepose import open_scene
from drivepose.geometry import se3

WIDTH, HEIGHT = 320, 240
N_FRAMES = 4


def known_pixels(width: int = WIDTH, height: int = HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels spread over the image (away from its border) and their depths (m)."""
    u, v = np.meshgrid(np.linspace(0.15 * width, 0.85 * width, 6), np.linspace(0.15 * height, 0.85 * height, 5))
    uv = np.c_[u.ravel(), v.ravel()]
    depth = np.linspace(4.0, 30.0, len(uv))
    return uv, depth


def posed_scene(path: Path, distortion: dict | None = None, masks: bool = False, boxes=None,
                cameras: int = 1) -> tuple[Path, dict[int, tuple[np.ndarray, np.ndarray]]]:
    make_scene(path, n_frames=N_FRAMES, cameras=cameras, width=WIDTH, height=HEIGHT, masks=masks, boxes=boxes,
               pose_sets=("original", "ground_truth", "perturbed"), distortion=distortion)
    scene = open_scene(path)
    gt = scene.pose_set("ground_truth")
    camera = scene.sensors["cam_0"].camera
    truth = {}
    for i in range(N_FRAMES):
        t_image = int(scene.frames("cam_0").timestamps_ns[i])
        t_scan = int(scene.frames("lidar").timestamps_ns[i])
        uv, depth = known_pixels()
        points_camera = camera.unproject(uv) * depth[:, None]
        T_lidar_from_camera = se3.inverse(gt.T_world_from_sensor("lidar", t_scan)[0]) @ gt.T_world_from_sensor(
            "cam_0", t_image)[0]
        points_lidar = se3.transform_points(T_lidar_from_camera, points_camera)
        scan = np.c_[points_lidar, np.ones(len(uv))].astype(np.float32)
        np.save(path / "sensors" / "lidar" / "data" / f"{i:06d}.npy", scan)  # the scan: points of known pixels
        truth[i] = (uv, depth)
    return path, truth
