"""Are the synthetic cameras and LiDAR geometrically consistent at ground truth? (For the photometric-bias probe.)

For a few LiDAR sweeps: every point (ground-truth pose) is re-intersected with the static mesh along the ray from
the LiDAR, and along the ray from each camera at its nearest image time (the camera pose the renderer used). A
visible point must be hit at its own distance; the mean and median of (hit distance - point distance) are printed in
mm. Non-zero values would mean the images and scans disagree, and any photometric calibration would be biased.

```
.venv/bin/drivepose convert synthetic --out /tmp/exp/def0_static --preset default --seed 0 --set moving_objects=0
.venv/bin/python benchmarks/synthetic_consistency.py /tmp/exp/def0_static --seed 0 --sweeps 10 30
```
"""
from __future__ import annotations

import argparse

import numpy as np

from drivepose.format.v1 import open_scene
from drivepose.geometry import se3
from drivepose_adapters.synthetic import render
from drivepose_adapters.synthetic.adapter import build, resolve
from drivepose_adapters.synthetic.config import Config


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", help="a synthetic scene converted with --preset default and moving_objects=0")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sweeps", type=int, nargs="+", default=[10, 30])
    a = ap.parse_args()
    model = build(resolve(Config(preset=a.preset, seed=a.seed, moving_objects=0)))
    static = render.MeshScene(*model.geometry.arrays())
    scene = open_scene(a.scene)
    gt = scene.pose_set("ground_truth")
    lidar = scene.lidars()[0]
    frames = scene.frames(lidar)
    for i in a.sweeps:
        t = int(frames.timestamps_ns[i])
        T_world_from_lidar = gt.T_world_from_sensor(lidar, np.array([t]))[0]
        points = se3.transform_points(T_world_from_lidar, scene.load_points(lidar, i)[:, :3].astype(np.float64))
        for sensor in [lidar, *scene.cameras()]:
            times = scene.frames(sensor).timestamps_ns
            j = int(np.argmin(np.abs(times - t)))
            T = gt.T_world_from_sensor(sensor, np.array([times[j]]))[0]
            in_front = se3.transform_points(se3.inverse(T), points)[:, 2] > 1.0 if sensor != lidar else \
                np.ones(len(points), bool)
            ray = points[in_front] - T[:3, 3]
            dist = np.linalg.norm(ray, axis=1)
            hit = static.cast(T[:3, 3], (ray / dist[:, None]).astype(np.float32))["t_hit"]
            e = hit - dist
            visible = np.abs(e) < 0.05  # the rest is occluded from this viewpoint
            print(f"sweep {i} {sensor:16s} dt {(times[j] - t) / 1e6:6.2f} ms  visible {visible.mean():.2f}  "
                  f"hit - point: mean {1000 * e[visible].mean():+.4f} mm, median {1000 * np.median(e[visible]):+.4f} mm")


if __name__ == "__main__":
    main()
