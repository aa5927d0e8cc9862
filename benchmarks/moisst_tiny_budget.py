"""MOISST's default schedule on the `tiny` preset with a shortened field budget: how far the extrinsic error falls.

The issue's test asks a `tiny` run of a few hundred iterations to halve the calibration error. This measures what
the default pipeline (stage 0, split stage 1, stage 2, trained refinement, acceptance test) gives with
`--calibration-iterations` / `--trajectory-iterations` and stage 0 as in tests/optimizers/test_photometric.py
(240 steps over 4 / 2 / 1 px, 15 k points), in-process on one thread like the tests.

```
.venv/bin/python benchmarks/moisst_tiny_budget.py --calibration-iterations 300 --trajectory-iterations 100
```
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from moisst_accuracy import compare, summarise  # noqa: E402

from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_adapters.synthetic import SyntheticAdapter  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calibration-iterations", type=int, default=300)
    ap.add_argument("--trajectory-iterations", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tiny"
        SyntheticAdapter(SyntheticAdapter.Config(preset="tiny", seed=args.seed)).convert(None, None, path, NullProgress())
        scene = open_scene(path)
        init, gt = scene.pose_set("original"), scene.pose_set("ground_truth")
        config = MoisstOptimizer.Config(device="cpu", seed=args.seed, subsequence_workers=1,
                                        calibration_iterations=args.calibration_iterations,
                                        trajectory_iterations=args.trajectory_iterations, photometric_iterations=240,
                                        photometric_blur_px=[4.0, 2.0, 1.0], photometric_points=15000)
        start = time.perf_counter()
        result = MoisstOptimizer(config).run(scene, init, scene.subsequences(), None, NullProgress())
        wall = time.perf_counter() - start
        after = compare(scene, result.pose_set, gt)
        summary = summarise(compare(scene, init, gt), after)
    print(json.dumps({"calibration_iterations": args.calibration_iterations,
                      "trajectory_iterations": args.trajectory_iterations, "wall_s": round(wall, 1),
                      "rot_deg": [round(v, 3) for v in summary["median_rot_deg"]],
                      "trans_cm": [round(v, 2) for v in summary["median_trans_cm"]],
                      "per_camera_after": {c: [round(e["rot_deg"], 3), round(e["trans_cm"], 2)]
                                           for c, e in after["extrinsics"].items()},
                      "ate_cm": [round(v, 2) for v in summary["ate_cm"]],
                      "accepted": result.pose_set.metadata.get("accepted")}))


if __name__ == "__main__":
    main()
