"""Can held-out LiDAR points pick the better of two finished MOISST runs on one scene, without ground truth?

Two workdirs of `moisst_trajectory_probe.py` (e.g. the refinement with the trajectory fixed and with it trained)
are restored from their checkpoints (nothing is optimised). Per subsequence, held-out points (voxels neither run's
photometric stages drew) are scored as in the acceptance test (drivepose/nerf/acceptance.py) under run A's poses
(E_cor and T_cor) and under run B's, on the same LiDAR returns and observations. Prints z over scans of the mean
gain of B over A (> 0: B explains the held-out colours better) next to both runs' true errors.

```
W=/tmp/exp/traj0
.venv/bin/python benchmarks/moisst_versus_probe.py /tmp/exp/def0 \\
    $W/photometric_refine_trajectory_lr_0 photometric_refine_trajectory_lr=0 \\
    $W/photometric_refine_trajectory_lr_0.05+photometric_refine_trajectory_prior_0.1 \\
        photometric_refine_trajectory_lr=0.05,photometric_refine_trajectory_prior=0.1
```
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from moisst_accuracy import compare  # noqa: E402
from moisst_trajectory_probe import _stage1_key  # noqa: E402

import drivepose.nerf.stages as stages  # noqa: E402
from drivepose.config import build_config  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.nerf.acceptance import Draw, block_z, used_rows  # noqa: E402
from drivepose.nerf.model import occupancy_of  # noqa: E402
from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings, scan_points  # noqa: E402
from drivepose.nerf.pose import compose_sensor_poses  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402
from drivepose_optimizers.moisst.optimizer import MoisstRun  # noqa: E402


def restored(scene, init, workdir: Path, overrides: list[str]):
    cfg = build_config(MoisstOptimizer.Config, None, [*overrides, "stage=both"])
    run = MoisstRun(cfg, scene, init, scene.subsequences(), workdir, NullProgress())
    if not run.restore() or "photometric_refine" not in run.completed:
        raise SystemExit(f"{workdir}: no finished run for {overrides}")
    result = run.result(0.0)
    return run, result


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("a_workdir", type=Path)
    ap.add_argument("a_overrides")
    ap.add_argument("b_workdir", type=Path)
    ap.add_argument("b_overrides")
    ap.add_argument("--init", default="original")
    ap.add_argument("--points", type=int, default=30000)
    a = ap.parse_args()
    stages.run_key = _stage1_key
    scene = open_scene(a.scene)
    init, gt = scene.pose_set(a.init), scene.pose_set("ground_truth")
    runs = [restored(scene, init, w, o.split(",")) for w, o in ((a.a_workdir, a.a_overrides),
                                                                 (a.b_workdir, a.b_overrides))]
    c = runs[0][0].cfg
    settings = PhotometricSettings(blur_px=(float(c.photometric_refine_blur_px[-1]),), max_points=a.points)
    sigma = settings.blur_px[-1]
    gains, blocks = [], []
    per_sub = {}
    for i, sub in enumerate(scene.subsequences()):
        run_a = runs[0][0]
        data = run_a.data(sub)
        trajs = [stages._trajectory_module(r.final_trajectories[sub.id], c) for r, _ in runs]
        draws = [Draw(None, c.photometric_points, c.seed + i)] + [Draw(t, c.photometric_points, c.seed + i)
                                                                   for t in trajs]
        exclude = used_rows(data, settings, draws)
        with torch.no_grad():
            pb = PhotometricProblem(data, occupancy_of(data, c), settings, seed=c.seed + 7919 + i,
                                    trajectory=trajs[0], exclude_rows=exclude)
            pb.update_visibility(run_a.extrinsic, 0)
            rays = (data.lidar_dirs * data.lidar_ranges[:, None])[torch.as_tensor(pb.pick)]
            scans = data.lidar_scan[torch.as_tensor(pb.pick)]
            losses = []
            for (run, _), traj in zip(runs, trajs):
                E = run.extrinsic.T_sensor_from_corrected(data.cameras, 0)[data.image_sensor]
                T = compose_sensor_poses(data.image_T_local_from_rig, traj.T_rig_from_corrected(data.image_tau),
                                         data.T_rig_from_camera[data.image_sensor], E)
                losses.append(pb.point_losses(T, scan_points(data, traj, scans, rays), sigma))
        seen = (torch.bincount(pb.pairs[:, 0], minlength=len(pb.points)) > 0).numpy()
        g = (losses[0] - losses[1]).numpy()[seen].astype(np.float64)
        b = scans.numpy()[seen]
        mean, z, n = block_z(g, b)
        per_sub[sub.id] = {"z": round(z, 2), "mean_gain": round(mean, 5), "scans": n}
        gains.append(g)
        blocks.append(b + 100_000 * i)
    mean, z, n = block_z(np.concatenate(gains), np.concatenate(blocks))
    truth = {}
    for name, (_, result) in zip("AB", runs):
        e = compare(scene, result.pose_set, gt)
        truth[name] = {"rot_deg": {s: round(v["rot_deg"], 3) for s, v in e["extrinsics"].items()},
                       "trans_cm": {s: round(v["trans_cm"], 2) for s, v in e["extrinsics"].items()},
                       "ate_cm": {k: round(100 * v, 2) for k, v in e["ate_m"].items()}}
    print(json.dumps({"b_over_a_z": round(z, 2), "mean_gain": round(mean, 5), "per_subsequence": per_sub,
                      "truth": truth}), flush=True)


if __name__ == "__main__":
    main()
