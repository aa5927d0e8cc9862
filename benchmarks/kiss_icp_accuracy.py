"""KISS-ICP baseline accuracy against synthetic ground truth: convert + optimize + compare, for a few seeds.

```
.venv/bin/python benchmarks/kiss_icp_accuracy.py --preset default --seeds 0 1 2
.venv/bin/python benchmarks/kiss_icp_accuracy.py --preset tiny --seeds 0 --anchors smooth --set anchor_window_s=0.2
.venv/bin/python benchmarks/kiss_icp_accuracy.py --preset default --seeds 0 --whole-scene   # one odometry run
.venv/bin/python benchmarks/kiss_icp_accuracy.py --seeds 0 --scene-set lidar_beams=64 --scene-set cameras=1  # denser
```
For each seed and anchor (`--anchors`, default all of `se3 first smooth`) it runs the `kiss-icp` optimizer from
`original` on the scene's subsequences (`--whole-scene`: on the whole scene) and compares `original` and the result
with `ground_truth` (`drivepose.compare.compare_pose_sets`, every rig timestamp): ATE after rigid alignment (RMSE,
cm), RPE between consecutive frames (translation cm, rotation deg), the rotation error after alignment, the largest
extrinsic change (must be 0: KISS-ICP leaves the calibration alone) and wall time. Also the odometry alone: its
alignment residual against `original` (from the record). Prints a markdown table and writes
`<out>/kiss_icp_<preset>[_whole][_<hash of the overrides>].json`. Ground truth is read here only; the optimizer
never sees it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

def errors(scene, pose_set, gt) -> dict:
    from drivepose.compare import compare_pose_sets

    r = compare_pose_sets(pose_set, gt)
    tr = r["trajectory"]
    cams = [s for s in scene.cameras() if s in r["extrinsics"]]
    return {"ate_aligned_cm": 100 * tr["ate_aligned_rmse_m"], "ate_cm": 100 * tr["ate_rmse_m"],
            "rotation_aligned_deg": tr["rotation_aligned_rmse_deg"],
            "rpe_cm": 100 * tr["rpe_translation_rmse_m"], "rpe_deg": tr["rpe_rotation_rmse_deg"],
            "camera_extrinsic_rot_deg_median": float(np.median([r["extrinsics"][c]["rotation_deg"] for c in cams]))
            if cams else None}


def extrinsic_change(init, result) -> tuple[float, float]:
    from drivepose.geometry import se3

    worst_r = worst_t = 0.0
    for s, T in init.extrinsics.items():
        r, t = se3.relative_error(result.extrinsics[s], T)
        worst_r, worst_t = max(worst_r, float(r)), max(worst_t, float(t))
    return worst_r, worst_t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--anchors", nargs="+", default=["se3", "first", "smooth"])
    ap.add_argument("--whole-scene", action="store_true", help="one odometry run over the whole scene")
    ap.add_argument("--out", type=Path, default=Path("/tmp/drivepose-bench-results"))
    ap.add_argument("--scenes", type=Path, default=Path("/tmp/drivepose-bench-scenes"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="kiss-icp config key=value")
    ap.add_argument("--scene-set", dest="scene_overrides", action="append", default=[],
                    help="synthetic adapter config key=value (e.g. lidar_beams=64); such scenes are cached apart")
    ap.add_argument("--threads", type=int, default=1, help="kiss-icp threads (default 1: timings on a shared box)")
    args = ap.parse_args(argv)

    from drivepose.config import build_config, config_hash
    from drivepose.format.v1 import open_scene
    from drivepose.odometry import kiss_icp_version
    from drivepose.progress import NullProgress
    from drivepose_adapters.synthetic import SyntheticAdapter
    from drivepose_optimizers.kiss_icp import KissIcpOptimizer

    args.out.mkdir(parents=True, exist_ok=True)
    results, rows = [], []
    for seed in args.seeds:
        tag = f"-{config_hash({'o': sorted(args.scene_overrides)}, 8)}" if args.scene_overrides else ""
        path = args.scenes / f"{args.preset}-seed{seed}{tag}"
        if not (path / "scene.json").exists():
            scene_config = build_config(SyntheticAdapter.Config, {"preset": args.preset, "seed": seed},
                                        args.scene_overrides)
            SyntheticAdapter(scene_config).convert(None, None, path, NullProgress())
        scene = open_scene(path)
        gt, init = scene.pose_set("ground_truth"), scene.pose_set("original")
        before = errors(scene, init, gt)
        subs = [] if args.whole_scene else scene.subsequences()
        for anchor in args.anchors:
            config = build_config(KissIcpOptimizer.Config, {"anchor": anchor, "threads": args.threads},
                                  args.overrides)
            t0 = time.perf_counter()
            result = KissIcpOptimizer(config).run(scene, init, subs, None, NullProgress())
            wall = time.perf_counter() - t0
            after = errors(scene, result.pose_set, gt)
            ext_r, ext_t = extrinsic_change(init, result.pose_set)
            res = result.record["alignment_residual"]
            results.append({"seed": seed, "preset": args.preset, "scene_overrides": args.scene_overrides,
                            "anchor": anchor, "overrides": args.overrides,
                            "whole_scene": args.whole_scene, "wall_s": wall, "scans": result.record["scans"],
                            "before": before, "after": after, "extrinsic_change": [ext_r, ext_t],
                            "record": result.record})
            rows.append(f"| {seed} | {anchor} | {before['ate_aligned_cm']:.2f} → {after['ate_aligned_cm']:.2f} | "
                        f"{before['rpe_cm']:.2f} → {after['rpe_cm']:.2f} | "
                        f"{before['rpe_deg']:.3f} → {after['rpe_deg']:.3f} | "
                        f"{before['rotation_aligned_deg']:.2f} → {after['rotation_aligned_deg']:.2f} | "
                        f"{100 * res['translation_rms_m']:.1f} / {res['rotation_rms_deg']:.2f} | "
                        f"{'unchanged' if max(ext_r, ext_t) < 1e-9 else f'{ext_r:.3g} / {ext_t:.3g}'} | "
                        f"{result.record['scans']} | {wall:.1f} |")
            print(rows[-1], flush=True)
    header = ("| seed | anchor | ATE aligned cm | RPE cm | RPE deg | rot. aligned deg | odometry vs original "
              "(cm / deg RMS) | extrinsic change (deg / m) | scans | wall s |\n"
              "|---|---|---|---|---|---|---|---|---|---|")
    print(f"\nkiss-icp {kiss_icp_version()}, preset {args.preset} {' '.join(args.scene_overrides)}, "
          f"{'whole scene' if args.whole_scene else 'subsequences'}, overrides {args.overrides or 'none'}")
    print(header)
    print("\n".join(rows))
    for anchor in args.anchors:
        sel = [r for r in results if r["anchor"] == anchor]
        mean = {k: (float(np.mean([r["before"][k] for r in sel])), float(np.mean([r["after"][k] for r in sel])))
                for k in ("ate_aligned_cm", "rpe_cm", "rpe_deg", "rotation_aligned_deg")}
        print(f"mean over seeds, {anchor}: " + ", ".join(f"{k} {b:.3f} → {a:.3f}" for k, (b, a) in mean.items())
              + f", wall {np.mean([r['wall_s'] for r in sel]):.1f} s")
    name = f"kiss_icp_{args.preset}" + ("_whole" if args.whole_scene else "")
    if args.overrides or args.scene_overrides:
        name += "_" + config_hash({"set": args.overrides, "scene": sorted(args.scene_overrides)}, 8)
    (args.out / f"{name}.json").write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
