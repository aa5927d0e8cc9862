"""Shared harness of the accuracy benchmarks: cached synthetic scenes, errors against ground truth, table rows.

```python
from accuracy_harness import synthetic_scene, pose_errors, format_row, HEADER
path = synthetic_scene(Path("/tmp/drivepose-bench-scenes"), "tiny", seed=0, overrides=["extrinsic_rotation_deg=5"])
errors = pose_errors(scene, pose_set, scene.pose_set("ground_truth"))
```
Every error is computed the same way for every optimizer, whether it keeps the rig (MOISST, SOAC, KISS-ICP) or
breaks it with per-image poses (nerfacto), so the numbers are comparable side by side:
- `extrinsic`: per non-reference sensor, the error of the pose set's `T_rig_from_sensor` (for a per-image method,
  its derived mean extrinsic);
- `per_image`: per camera, the error of `T_world_from_camera` at every frame of that camera
  (`drivepose.compare.compare_pose_sets`, which reads per-frame overrides), mean over frames;
- `ate_cm`: the rig trajectory's ATE after rigid alignment (RMSE, `compare_pose_sets`);
- `rig_spread`: per camera, the RMS over frames of the rotation / translation between the extrinsic each frame
  implies (inv(T_world_from_rig(t)) . T_world_from_camera(t)) and their mean: 0 for a rig-consistent pose set.
Ground truth is read here only; optimizers never see it.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose.geometry import se3


def synthetic_scene(scenes_dir: Path, preset: str, seed: int, overrides: Iterable[str] = ()) -> Path:
    """Path of the synthetic scene (converted once, then cached under `scenes_dir`, keyed by the overrides)."""
    from drivepose.config import build_config
    from drivepose.progress import NullProgress
    from drivepose_adapters.synthetic import SyntheticAdapter

    overrides = sorted(overrides)
    tag = "-" + hashlib.sha256(json.dumps(overrides).encode()).hexdigest()[:8] if overrides else ""
    path = Path(scenes_dir) / f"{preset}-seed{seed}{tag}"
    if not (path / "scene.json").exists():
        config = build_config(SyntheticAdapter.Config, {"preset": preset, "seed": seed}, overrides)
        SyntheticAdapter(config).convert(None, None, path, NullProgress())
    return path


def rig_spread(scene, pose_set) -> dict[str, dict[str, float]]:
    out = {}
    for cam in scene.cameras():
        ts = scene.frames(cam).timestamps_ns
        T = se3.inverse(pose_set.T_world_from_rig(ts, outside="clamp")) @ pose_set.T_world_from_sensor(
            cam, ts, outside="clamp")
        R_mean = Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix()
        T_mean = se3.make(R_mean, T[:, :3, 3].mean(axis=0))
        rot, trans = se3.relative_error(T, np.broadcast_to(T_mean, T.shape))
        out[cam] = {"rot_deg": float(np.sqrt(np.mean(rot ** 2))), "trans_cm": float(100 * np.sqrt(np.mean(trans ** 2)))}
    return out


def pose_errors(scene, pose_set, gt) -> dict:
    from drivepose.compare import compare_pose_sets

    c = compare_pose_sets(pose_set, gt)
    ext = {s: {"rot_deg": float(v["rotation_deg"]), "trans_cm": float(100 * v["translation_m"])}
           for s, v in c["extrinsics"].items() if s != gt.reference_sensor}
    per_image = {s: {"rot_deg": float(c["sensors"][s]["rotation_deg_mean"]),
                     "trans_cm": float(100 * c["sensors"][s]["translation_m_mean"])} for s in scene.cameras()}
    spread = rig_spread(scene, pose_set)
    return {
        "extrinsic": ext, "per_image": per_image, "rig_spread": spread,
        "ate_cm": float(100 * c["trajectory"]["ate_aligned_rmse_m"]),
        "summary": {
            "ext_rot_median": float(np.median([v["rot_deg"] for v in ext.values()])),
            "ext_rot_max": float(np.max([v["rot_deg"] for v in ext.values()])),
            "ext_trans_median": float(np.median([v["trans_cm"] for v in ext.values()])),
            "ext_trans_max": float(np.max([v["trans_cm"] for v in ext.values()])),
            "image_rot_mean": float(np.mean([v["rot_deg"] for v in per_image.values()])),
            "image_trans_mean": float(np.mean([v["trans_cm"] for v in per_image.values()])),
            "spread_rot_max": float(np.max([v["rot_deg"] for v in spread.values()])),
            "spread_trans_max": float(np.max([v["trans_cm"] for v in spread.values()])),
        },
    }


HEADER = ("| method | level | seed | ext. rot deg median (max) | ext. trans cm median (max) | per-image rot deg | "
          "per-image trans cm | ATE cm | rig spread deg / cm (max) | wall s |\n"
          "|---|---|---|---|---|---|---|---|---|---|")


def format_row(method: str, level: str, seed: int, before: dict, after: dict, wall_s: float) -> str:
    b, a = before["summary"], after["summary"]
    return (f"| {method} | {level} | {seed} | {b['ext_rot_median']:.2f} → {a['ext_rot_median']:.2f} "
            f"({a['ext_rot_max']:.2f}) | {b['ext_trans_median']:.1f} → {a['ext_trans_median']:.1f} "
            f"({a['ext_trans_max']:.1f}) | {b['image_rot_mean']:.2f} → {a['image_rot_mean']:.2f} | "
            f"{b['image_trans_mean']:.1f} → {a['image_trans_mean']:.1f} | {before['ate_cm']:.1f} → "
            f"{after['ate_cm']:.1f} | {a['spread_rot_max']:.2f} / {a['spread_trans_max']:.1f} | {wall_s:.0f} |")
