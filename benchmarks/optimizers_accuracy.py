"""Optimizers side by side against synthetic ground truth: for each extrinsic perturbation level and seed, convert a
synthetic scene, run every optimizer from `original` on its subsequences, and print the MOISST-style table.

```
.venv/bin/python benchmarks/optimizers_accuracy.py --preset default --seeds 0 1 2 --methods moisst nerfacto kiss-icp
.venv/bin/python benchmarks/optimizers_accuracy.py --preset tiny --seeds 0 --methods nerfacto \
    --set nerfacto:iterations=300 --set nerfacto:camera_rays=1024
```
Levels (`--levels`, rotation deg : translation m) default to the issue's 2:0.2 and 5:0.5; each is the synthetic
adapter's exact extrinsic error of every non-reference sensor (`extrinsic_rotation_deg`, `extrinsic_translation_m`;
the trajectory keeps the preset's drift and jitter). `--set METHOD:key=value` overrides one optimizer option,
`--set key=value` that option of every optimizer whose config has it, `--scene-set key=value` a synthetic adapter
option. Methods are loaded by plugin name, so a new optimizer needs no code here. Columns (`accuracy_harness.py`):
extrinsic rotation / translation error median (max) over the non-reference sensors, per-image camera pose error
(mean over frames and cameras), rig ATE after alignment, rig spread (0 for rig-consistent methods), wall time.
Writes `<out>/optimizers_<preset>[_<tag or hash>].json`. Ground truth is read here only.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy_harness import HEADER, format_row, pose_errors, synthetic_scene  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--levels", nargs="+", default=["2:0.2", "5:0.5"], help="rotation_deg:translation_m")
    ap.add_argument("--methods", nargs="+", default=["moisst", "nerfacto", "kiss-icp"])
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="METHOD:key=value for one method, or key=value for every method whose config has that field")
    ap.add_argument("--common-set", dest="common", action="append", default=[], help="same as --set key=value")
    ap.add_argument("--tag", default=None, help="name of the JSON output (default: from the overrides)")
    ap.add_argument("--scene-set", dest="scene_overrides", action="append", default=[])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--out", type=Path, default=Path("/tmp/drivepose-bench-results"))
    ap.add_argument("--scenes", type=Path, default=Path("/tmp/drivepose-bench-scenes"))
    args = ap.parse_args(argv)

    from drivepose.config import build_config
    from drivepose.optimization import config_fields as config_fields_of
    from drivepose.format.v1 import open_scene
    from drivepose.plugins import load_plugin
    from drivepose.progress import NullProgress, RichProgress

    per_method: dict[str, list[str]] = {m: [] for m in args.methods}
    for o in args.overrides:
        method, colon, kv = o.partition(":")
        if not colon or "=" in method:  # key=value (a value may hold ':'): for every method that has the field
            args.common.append(o)
        elif method not in per_method or not kv:
            ap.error(f"--set {o!r}: use METHOD:key=value with METHOD one of {args.methods}, or key=value")
        else:
            per_method[method].append(kv)
    progress = RichProgress() if sys.stderr.isatty() else NullProgress()
    args.out.mkdir(parents=True, exist_ok=True)
    rows, results = [], []
    for level in args.levels:
        rot, _, trans = level.partition(":")
        for seed in args.seeds:
            path = synthetic_scene(args.scenes, args.preset, seed, [f"extrinsic_rotation_deg={rot}",
                                                                   f"extrinsic_translation_m={trans}",
                                                                   *args.scene_overrides])
            scene = open_scene(path)
            gt, init = scene.pose_set("ground_truth"), scene.pose_set("original")
            before = pose_errors(scene, init, gt)
            for method in args.methods:
                cls = load_plugin("optimizer", method)
                defaults = {"seed": seed} if "seed" in config_fields_of(cls.Config) else {}
                if "device" in config_fields_of(cls.Config):
                    defaults["device"] = args.device
                fields = config_fields_of(cls.Config)
                own = [kv for kv in args.common if kv.partition("=")[0].split(".")[0] in fields] + per_method[method]
                config = build_config(cls.Config, defaults, own)
                t0 = time.perf_counter()
                result = cls(config).run(scene, init, scene.subsequences(), None, progress)
                wall = time.perf_counter() - t0
                after = pose_errors(scene, result.pose_set, gt)
                results.append({"method": method, "level": level, "seed": seed, "preset": args.preset,
                                "overrides": own, "scene_overrides": args.scene_overrides,
                                "wall_s": wall, "before": before, "after": after,
                                "record": {k: v for k, v in result.record.items() if k not in ("stages",)}})
                rows.append(format_row(method, level, seed, before, after, wall))
                print(rows[-1], flush=True)
    print(f"\npreset {args.preset}, seeds {args.seeds}, overrides {args.overrides or 'none'} {args.common} "
          f"{' '.join(args.scene_overrides)}")
    print(HEADER)
    print("\n".join(rows))
    tag = ""
    if args.overrides or args.scene_overrides or args.common:
        tag = "_" + hashlib.sha256(json.dumps([args.overrides, args.scene_overrides, args.common]).encode()
                                   ).hexdigest()[:8]
    if args.tag:
        tag = f"_{args.tag}"
    (args.out / f"optimizers_{args.preset}{tag}.json").write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
