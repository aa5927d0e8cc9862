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
Writes `<out>/optimizers_<preset>[_<tag or hash>].json` after every run (atomically), so an interrupted benchmark
keeps what it measured; a rerun with the same arguments skips every (method, level, seed) already in that file with
the same effective optimizer config (ok or failed; `--retry-failed` reruns the failed ones, `--rerun` all; a
changed default is a new run) and prints the whole table. A run that raises
(an optimizer diverging, a missing input) is recorded with its error and where it stopped (`accuracy_harness.py`:
the progress task and how far it got) and shown as a "diverged in ..." row; the other runs go on. Exit status 1 when a
run raised something other than a `DriveposeError` (a bug: the traceback is in the JSON). Ground truth is read here
only.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy_harness import (HEADER, ResultsFile, format_failure_row, format_row, guarded_run,  # noqa: E402
                              pose_errors, synthetic_scene)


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
    ap.add_argument("--retry-failed", action="store_true", help="rerun the runs the output file records as failed")
    ap.add_argument("--rerun", action="store_true", help="rerun every run, even those already in the output file")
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
    tag = ""
    if args.overrides or args.scene_overrides or args.common:
        tag = "_" + hashlib.sha256(json.dumps([args.overrides, args.scene_overrides, args.common]).encode()
                                   ).hexdigest()[:8]
    if args.tag:
        tag = f"_{args.tag}"
    results = ResultsFile(args.out / f"optimizers_{args.preset}{tag}.json",
                          key=("method", "level", "seed", "preset", "overrides", "scene_overrides", "config"))

    def own_overrides(method: str, cls) -> list[str]:
        fields = config_fields_of(cls.Config)
        return [kv for kv in args.common if kv.partition("=")[0].split(".")[0] in fields] + per_method[method]

    rows, failures, reused = [], [], 0
    for level in args.levels:
        rot, _, trans = level.partition(":")
        for seed in args.seeds:
            scene = gt = init = before = None
            for method in args.methods:
                cls = load_plugin("optimizer", method)
                own = own_overrides(method, cls)
                defaults = {"seed": seed} if "seed" in config_fields_of(cls.Config) else {}
                if "device" in config_fields_of(cls.Config):
                    defaults["device"] = args.device
                config = build_config(cls.Config, defaults, own)
                # the effective config is part of the key: a changed default reruns instead of reusing
                key = dict(method=method, level=level, seed=seed, preset=args.preset, overrides=own,
                           scene_overrides=args.scene_overrides, config=dataclasses.asdict(config))
                entry = results.get(**key)
                if entry is not None and not args.rerun and not (args.retry_failed and
                                                                 entry.get("status") == "failed"):
                    reused += 1
                else:
                    if scene is None:
                        path = synthetic_scene(args.scenes, args.preset, seed, [
                            f"extrinsic_rotation_deg={rot}", f"extrinsic_translation_m={trans}",
                            *args.scene_overrides])
                        scene = open_scene(path)
                        gt, init = scene.pose_set("ground_truth"), scene.pose_set("original")
                        before = pose_errors(scene, init, gt)
                    outcome = guarded_run(
                        lambda p, cls=cls, config=config: cls(config).run(scene, init, scene.subsequences(), None, p),
                        progress)
                    entry = {**key, "before": before, **outcome.entry()}
                    if outcome.ok:
                        entry["after"] = pose_errors(scene, outcome.result.pose_set, gt)
                        entry["record"] = {k: v for k, v in outcome.result.record.items() if k not in ("stages",)}
                    results.add(entry)
                if entry.get("status", "ok") == "ok":
                    rows.append(format_row(method, level, seed, entry["before"], entry["after"], entry["wall_s"]))
                else:
                    rows.append(format_failure_row(method, level, seed, entry["before"], entry["failure"],
                                                   entry["wall_s"]))
                    failures.append(entry)
                print(rows[-1], flush=True)
    print(f"\npreset {args.preset}, seeds {args.seeds}, overrides {args.overrides or 'none'} {args.common} "
          f"{' '.join(args.scene_overrides)}; {reused} of {len(rows)} runs read from {results.path}")
    print(HEADER)
    print("\n".join(rows))
    for e in failures:
        f = e["failure"]
        print(f"- {e['method']} {e['level']} seed {e['seed']}: {f['type']} in {f.get('at') or '?'}: {f['message']}")
    if any(e["failure"].get("unexpected") for e in failures):
        print("some runs raised an unexpected exception (not a DriveposeError): tracebacks in the JSON")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
