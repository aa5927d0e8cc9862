"""How well can the MOISST field fit the images when the poses are exact?

Trains the `moisst` field on one subsequence of a synthetic scene, started from `ground_truth` with every pose
correction frozen (learning rates 0), and prints the training PSNR over iterations. If this ceiling is low, pose
gradients from the photometric loss are weak and biased no matter how the pose schedule is tuned.

    .venv/bin/python benchmarks/moisst_psnr_ceiling.py SCENE --iterations 1000
"""
from __future__ import annotations

import argparse
import json
import time

import drivepose
from drivepose.progress import NullProgress
from drivepose_optimizers.moisst import MoisstOptimizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", help="a synthetic scene with a ground_truth pose set")
    parser.add_argument("--iterations", type=int, default=1000)
    args = parser.parse_args()
    scene = drivepose.open_scene(args.scene)
    config = MoisstOptimizer.Config(stage="calibration", device="cpu", calibration_iterations=args.iterations,
                                    calibration_subsequences=1, coarse_to_fine_start=0.0, coarse_to_fine_end=0.3,
                                    extrinsic_lr=0.0, extrinsic_lr_final=0.0, trajectory_lr=0.0,
                                    trajectory_residual_lr=0.0, log_every=50)
    started = time.perf_counter()
    result = MoisstOptimizer(config).run(scene, scene.pose_set("ground_truth"), scene.subsequences()[:1], None,
                                         NullProgress())
    log = next(st for name, st in result.record["stages"].items() if name.startswith("calibration"))["log"]
    rows = [{"iteration": e["iteration"], "psnr": round(e["psnr"], 2)} for e in log]
    print(json.dumps({"scene": args.scene, "wall_s": round(time.perf_counter() - started, 1), "psnr": rows[-1]["psnr"],
                      "curve": rows[::4] + rows[-1:]}, indent=1))


if __name__ == "__main__":
    main()
