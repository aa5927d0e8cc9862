"""Probe of MOISST's stage 2 (trajectory) and refinement: several stage-2 settings on one shared stage 0 + 1.

A whole MOISST run costs 15-25 min here; stage 0 + 1 are two thirds of it and do not depend on stage-2 settings.
This probe runs them once (checkpoint in `--workdir`), then for each variant copies that checkpoint and runs only
stage 2 and the photometric refinement, and prints the accuracy summary of `moisst_accuracy.py` (per-subsequence
ATE, extrinsic errors) as one JSON line per variant.

```
.venv/bin/drivepose convert synthetic --out /tmp/exp/def0 --preset default --seed 0
.venv/bin/python benchmarks/moisst_trajectory_probe.py /tmp/exp/def0 --workdir /tmp/exp/traj0 \
    base trajectory_iterations=600 "trajectory_lidar_rays=8192"
```
A variant is `name` (no override) or one or more `key=value` joined by `,`. Only settings that stage 0 and 1 do not
read may differ between variants (stage 2's, the refinement's); the probe refuses others. A variant that changes
only the refinement (`photometric_refine*` keys) starts from a shared stage-2 checkpoint (`--workdir`/stage2, run
once with the default stage 2) and costs only the refinement (~2 min). Ground truth is read here only.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from moisst_accuracy import compare, summarise  # noqa: E402
from moisst_calibration_probe import PrintProgress  # noqa: E402

import drivepose.nerf.stages as stages  # noqa: E402
from drivepose.config import build_config  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.nerf.checkpoint import run_key  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402

# What only stage 2 and the refinement read: a checkpoint of stages 0 + 1 is valid whatever these are. (Stage 1
# trains T_cor too, so T_cor's architecture and learning rates are not among them.)
STAGE2_ONLY = {"stage", "warm_start_trajectory", "trajectory_iterations", "trajectory_iterations_cold",
               "trajectory_camera_rays", "trajectory_lidar_rays"}


def _refinement_key(key: str) -> bool:
    return key.startswith("photometric_refine")


def _stage2_only(key: str) -> bool:  # the acceptance test runs after everything
    return key in STAGE2_ONLY or _refinement_key(key) or key.startswith("acceptance")


def _refine_only(overrides: list[str]) -> bool:
    return bool(overrides) and all(_refinement_key(kv.split("=", 1)[0]) for kv in overrides)


def _stage1_key(config_dict, init, subsequences, scene_name):
    kept = {k: v for k, v in config_dict.items() if not _stage2_only(k)}
    return run_key(kept, init, subsequences, scene_name)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--init", default="original")
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--set", action="append", default=[], help="an override of every run (stages 0 and 1 too)")
    a = ap.parse_args()
    variants = {v: v.split(",") if "=" in v else [] for v in a.variants}  # name -> its overrides
    for v, overrides in variants.items():
        for kv in overrides:
            if not _stage2_only(kv.split("=", 1)[0]):
                ap.error(f"variant {v!r}: {kv!r} changes stage 0 or 1; use --set for those")
    stages.run_key = _stage1_key  # the probe's key ignores stage-2 settings (see STAGE2_ONLY)
    scene = open_scene(a.scene)
    init, gt = scene.pose_set(a.init), scene.pose_set("ground_truth")
    subs = scene.subsequences()
    before = compare(scene, init, gt)
    base_dir = a.workdir / "stage1"
    base_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    cfg = build_config(MoisstOptimizer.Config, None, [*a.set, "acceptance_check=false", "stage=calibration"])
    MoisstOptimizer(cfg).run(scene, init, subs, base_dir, PrintProgress())
    print(json.dumps({"stage1_wall_s": round(time.time() - t0, 1)}), flush=True)
    stage2_dir = a.workdir / "stage2"
    if any(_refine_only(o) for o in variants.values()):  # stage 2 once, without the refinement
        stage2_dir.mkdir(parents=True, exist_ok=True)
        for f in base_dir.glob("*_checkpoint.pt"):
            if not (stage2_dir / f.name).exists():
                shutil.copy(f, stage2_dir / f.name)
        # no acceptance test in the shared runs: a variant's checkpoint would hold their decision (about other poses)
        cfg = build_config(MoisstOptimizer.Config, None, [*a.set, "photometric_refine=false", "acceptance_check=false",
                                                          "stage=both"])
        MoisstOptimizer(cfg).run(scene, init, subs, stage2_dir, PrintProgress())
    for v, overrides in variants.items():
        work = a.workdir / v.replace("=", "_").replace(",", "+")
        work.mkdir(parents=True, exist_ok=True)
        for f in (stage2_dir if _refine_only(overrides) else base_dir).glob("*_checkpoint.pt"):
            shutil.copy(f, work / f.name)
        t1 = time.time()
        cfg = build_config(MoisstOptimizer.Config, None, [*a.set, *overrides, "stage=both"])
        result = MoisstOptimizer(cfg).run(scene, init, subs, work, PrintProgress())
        after = compare(scene, result.pose_set, gt)
        print(json.dumps({"variant": v, "wall_s": round(time.time() - t1, 1), "summary": summarise(before, after),
                          "ate_m": after["ate_m"], "ate_parts_cm": after["ate_parts_cm"],
                          "extrinsics": after["extrinsics"]}), flush=True)


if __name__ == "__main__":
    main()
