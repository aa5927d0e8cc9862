"""Short MOISST calibration-stage probe: one scene, one config, per-camera extrinsic error against ground truth.

Used for the schedule experiments of docs/moisst.md ("What we tried"): cheaper than moisst_accuracy.py (stage 1
only, usually one subsequence), so several configurations fit in an hour of the shared CPU.

```
.venv/bin/drivepose convert synthetic --out /tmp/exp/mid --preset default --seed 0 \\
    --set length_m=22 --set frames=35 --set subsequence_length_m=21 --set moving_objects=1
.venv/bin/python benchmarks/moisst_calibration_probe.py /tmp/exp/mid original base \\
    stage=calibration calibration_iterations=600
.venv/bin/python benchmarks/moisst_calibration_probe.py /tmp/exp/mid ground_truth late_gt \\
    stage=calibration calibration_iterations=600 pose_warmup=0.6
```
Prints progress every 50 iterations (loss, PSNR, largest correction) and one JSON line at the end: per camera
(rotation deg, translation cm) before -> after, and the medians. Ground truth is read here only.
"""
from __future__ import annotations

import contextlib
import json
import sys
import time

import numpy as np

from drivepose.config import build_config
from drivepose.format.v1 import open_scene
from drivepose.geometry import se3
from drivepose_optimizers.moisst import Config, MoisstOptimizer


class _PrintTask:
    def __init__(self, description: str, t0: float):
        self.description, self.n, self.t0 = description, 0, t0

    def advance(self, n: float = 1, **fields) -> None:
        self.n += n
        if self.n % 50 == 0:
            shown = {k: round(v, 3) if isinstance(v, float) else v for k, v in fields.items()}
            print(self.description, self.n, shown, f"{time.time() - self.t0:.0f} s", flush=True)

    def update(self, **fields) -> None:
        pass


class PrintProgress:
    def __init__(self):
        self.t0 = time.time()

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None):
        yield _PrintTask(description, self.t0)

    def log(self, message: str) -> None:
        print(message, flush=True)


def main(argv: list[str]) -> None:
    if len(argv) < 3:
        sys.exit(__doc__)
    scene_path, init_name, tag, overrides = argv[0], argv[1], argv[2], argv[3:]
    scene = open_scene(scene_path)
    init, truth = scene.pose_set(init_name), scene.pose_set("ground_truth")
    t0 = time.time()
    result = MoisstOptimizer(build_config(Config, None, overrides)).run(scene, init, scene.subsequences(), None,
                                                                        PrintProgress())
    cams = {}
    for s in truth.extrinsics:
        if s == truth.reference_sensor:
            continue
        r0, t0_ = se3.relative_error(init.extrinsics[s], truth.extrinsics[s])
        r1, t1 = se3.relative_error(result.pose_set.extrinsics[s], truth.extrinsics[s])
        cams[s] = [round(r0, 3), round(100 * t0_, 2), round(r1, 3), round(100 * t1, 2)]
    print(json.dumps({"tag": tag, "init": init_name, "overrides": overrides, "wall_s": round(time.time() - t0, 1),
                      "cameras_rot_deg_trans_cm_before_after": cams,
                      "median_rot_deg": float(np.median([v[2] for v in cams.values()])),
                      "median_trans_cm": float(np.median([v[3] for v in cams.values()]))}))


if __name__ == "__main__":
    main(sys.argv[1:])
