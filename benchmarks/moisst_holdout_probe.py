"""Is a MOISST extrinsic change supported by LiDAR points the optimizer never used? A probe for an acceptance test.

For a finished run (a workdir of `moisst_trajectory_probe.py`), this loads the result from its checkpoint and, per
subsequence, draws a *held-out* set of LiDAR points (another seed than the run's) on the result's trajectory. It
then scores the photometric colour spread (stage 0's robust loss, finest level) of those points with the result's
extrinsics, and with one camera at a time put back to the input extrinsic. Per camera it prints the mean paired
per-point difference (input - result; > 0: the result is better) and its z-score over the points: a change the
held-out points do not support has z near 0 (or < 0).

```
.venv/bin/python benchmarks/moisst_holdout_probe.py /tmp/exp/def0 --init ground_truth \
    --workdir /tmp/exp/trajgt0/photometric_refine_trajectory_lr_0 --set photometric_refine_trajectory_lr=0
```
Ground truth is read here only, to print each camera's error next to its score.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from moisst_trajectory_probe import _stage1_key  # noqa: E402

import drivepose.nerf.stages as stages  # noqa: E402
from drivepose.config import build_config  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose.nerf.data import SubsequenceData  # noqa: E402
from drivepose.nerf.model import occupancy_of  # noqa: E402
from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings, _spread_points  # noqa: E402
from drivepose.nerf.pose import ExtrinsicCorrection  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402


def per_point_loss(pb: PhotometricProblem, ext: ExtrinsicCorrection, sigma: float) -> torch.Tensor:
    """(N_points,) summed robust colour residual of each point over its observations (`pb.pairs`)."""
    return pb.point_losses(pb.camera_poses(ext, 0), pb.current_points(), sigma)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--workdir", required=True, type=Path, help="a finished run's workdir (copied, not changed)")
    ap.add_argument("--init", default="original")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--holdout-seed", type=int, default=1000)
    ap.add_argument("--points", type=int, default=30000)
    ap.add_argument("--sigma", type=float, default=0.5)
    ap.add_argument("--per-camera", action="store_true", help="also score one camera at a time put back to the input "
                    "and the whole input, over points (not scans)")
    a = ap.parse_args()
    stages.run_key = _stage1_key  # the key the trajectory probe's checkpoints were written with
    scene = open_scene(a.scene)
    init, gt = scene.pose_set(a.init), scene.pose_set("ground_truth")
    cfg = build_config(MoisstOptimizer.Config, None, [*a.set, "stage=both"])
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "work"
        shutil.copytree(a.workdir, work)
        result = MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), work, NullProgress())
    acceptance = result.record["stages"].get("acceptance")
    errors = {c: [round(float(x), 3) for x in se3.relative_error(result.pose_set.extrinsics[c], gt.extrinsics[c])]
              for c in scene.cameras()}
    print(json.dumps({"acceptance": acceptance, "returned_errors_deg_m": errors}), flush=True)
    if not a.per_camera:
        return
    final = result.pose_set if acceptance is None or acceptance["accepted"] else None
    if final is None:
        raise SystemExit("the run returned its input: rerun with --set acceptance_check=false for --per-camera")
    cams = scene.cameras()
    settings = PhotometricSettings(max_points=a.points, blur_px=(a.sigma,))
    dev = torch.device("cpu")
    out = {}
    for sub in scene.subsequences():
        def problem(pose_set):
            data = SubsequenceData(scene, pose_set, sub, cams, scene.lidars(), dev)
            return PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=a.holdout_seed)

        zero = ExtrinsicCorrection(cams)
        ref = problem(final)
        ref.update_visibility(zero, 0)
        with torch.no_grad():
            loss_final = per_point_loss(ref, zero, a.sigma)
        for c in cams:
            swapped = replace(final, name="swap", extrinsics={**final.extrinsics, c: init.extrinsics[c]})
            pb = problem(swapped)
            pb.pairs = ref.pairs  # same points (same trajectory and seed), same observations: a paired comparison
            with torch.no_grad():
                d = (per_point_loss(pb, zero, a.sigma) - loss_final).numpy()
            seen = np.zeros(len(d), bool)
            cam_of_image = ref.data.image_sensor[ref.pairs[:, 1]].numpy()
            seen[ref.pairs[:, 0].numpy()[cam_of_image == cams.index(c)]] = True
            d = d[seen]
            z = float(d.mean() / (d.std(ddof=1) / np.sqrt(len(d)))) if len(d) > 1 else 0.0
            err_in = se3.relative_error(init.extrinsics[c], gt.extrinsics[c])
            err_out = se3.relative_error(final.extrinsics[c], gt.extrinsics[c])
            row = {"points": int(len(d)), "mean_gain": float(d.mean()), "z": round(z, 2),
                   "input_err_deg_cm": [round(float(err_in[0]), 3), round(100 * float(err_in[1]), 2)],
                   "result_err_deg_cm": [round(float(err_out[0]), 3), round(100 * float(err_out[1]), 2)]}
            out.setdefault(sub.id, {})[c] = row
            print(json.dumps({"subsequence": sub.id, "camera": c, **row}), flush=True)
        # The whole input (its trajectory and extrinsics) against the whole result, on the same LiDAR returns
        # (each placed by its own pose set's trajectory) and the same observations.
        whole = problem(init)
        d = ref.data
        scan_time_s = (d.scan_timestamps_ns[d.lidar_scan.cpu().numpy()] - d.t0_ns) * 1e-9
        pick = _spread_points(d.points_local, scan_time_s, settings.voxel_m, settings.time_window_s,
                              settings.max_points, a.holdout_seed)
        w = whole.data
        if not np.array_equal(w.scan_timestamps_ns, d.scan_timestamps_ns):
            raise SystemExit(f"subsequence {sub.id}: the two pose sets' data have different scans")
        pick_t = torch.as_tensor(pick)
        scan = d.lidar_scan[pick_t]
        ray = (d.lidar_dirs * d.lidar_ranges[:, None])[pick_t]
        T = (w.scan_T_local_from_rig @ w.T_rig_from_lidar[w.scan_sensor])[scan]
        whole.points = ((T[:, :3, :3] @ ray[:, :, None])[:, :, 0] + T[:, :3, 3]).float()
        whole.pairs = ref.pairs
        with torch.no_grad():
            g = (per_point_loss(whole, zero, a.sigma) - loss_final).numpy()
        g = g[np.bincount(ref.pairs[:, 0].numpy(), minlength=len(g)) > 0]
        z = float(g.mean() / (g.std(ddof=1) / np.sqrt(len(g))))
        print(json.dumps({"subsequence": sub.id, "camera": "all (input trajectory + extrinsics)", "points": len(g),
                          "mean_gain": float(g.mean()), "z": round(z, 2)}), flush=True)


if __name__ == "__main__":
    main()
