"""Speed and scaling: the bench's metric stage with each executor, and the optimizers' wall time per stage.

```
.venv/bin/python benchmarks/speed.py scaleout --preset default --runs sequential process-1 process-2
.venv/bin/python benchmarks/speed.py stages --methods moisst soac nerfacto kiss-icp --threads auto 1
.venv/bin/python benchmarks/speed.py stages --preset tiny --budget short --methods moisst \
    --out benchmarks/work/speed-tiny.json                              # a smoke run
```
- `scaleout`: the synthetic scene of `--preset` (seed 0) gets three pose sets derived from `ground_truth`
  (cameras off by 1 deg / 10 cm; every rig pose off by 0.2 deg / 5 cm; both), and `drivepose bench` scores them,
  `original` and the reference with `--metrics` on every subsequence, once per run of `--runs`: `sequential`,
  `process-N` (a pool of N workers), `ray-N` (a local Ray instance with N CPUs, its start-up included). Every run
  starts from a fresh copy of the scene with no stored result and no metric cache (COLMAP features included), so
  each does the same jobs. Recorded per run: wall time, CPU time, speed-up over the first run, and the largest
  relative difference of its values from the first run's.
- `stages`: `drivepose optimize` of each method from `original` on the scene at level 2:0.2, with `--budget`'s
  overrides (`OPTIMIZER_BUDGETS` in `_common.py`), once per `--threads` value (`OMP_NUM_THREADS` of the optimizer
  process; `auto`: unset). Recorded: wall time per stage from the optimizer's record, CPU time, peak memory.
Each configuration is one entry of `--out`; a rerun replaces it.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from _common import (
    RESULTS,
    WORK,
    Results,
    derived_pose_set,
    drivepose,
    machine,
    optimizer_overrides,
    pose_set_name,
    synthetic_scene,
)

METRICS = "reprojection,track-length,p2m,prec"
SEED = 0
LEVEL = {"extrinsic_rotation_deg": 2.0, "extrinsic_translation_m": 0.2}
DERIVED = {"extrinsic-1x": ((1.0, 0.10), None), "trajectory-1x": (None, (0.2, 0.05)),
           "both-1x": ((1.0, 0.10), (0.2, 0.05))}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="question", required=True)
    scale = sub.add_parser("scaleout", help="the bench's metric stage with each executor")
    scale.add_argument("--runs", nargs="+", default=["process-1", "process-2"])
    scale.add_argument("--metrics", default=METRICS)
    scale.add_argument("--set", dest="metric_overrides", action="append", default=[], metavar="METRIC.KEY=VALUE")
    stages = sub.add_parser("stages", help="the optimizers' wall time per stage")
    stages.add_argument("--methods", nargs="+", default=["moisst", "soac", "nerfacto", "kiss-icp"])
    stages.add_argument("--budget", default="default", help="a row of OPTIMIZER_BUDGETS in _common.py")
    stages.add_argument("--threads", nargs="+", default=["auto"], help="OMP_NUM_THREADS values; auto: unset")
    for p in (scale, stages):
        p.add_argument("--preset", choices=["default", "tiny"], default="default")
        p.add_argument("--out", type=Path, default=RESULTS / "speed.json")
        p.add_argument("--work", type=Path, default=WORK)
    return ap.parse_args(argv)


# --- scale-out ----------------------------------------------------------------------------------------------------
def add_derived(scene_path: Path) -> list[str]:
    from drivepose import open_scene

    scene = open_scene(scene_path)
    truth = scene.pose_set("ground_truth")
    for name, (extrinsic, jitter) in DERIVED.items():
        if name not in scene.pose_sets():
            scene.write_pose_set(derived_pose_set(truth, name, 0, scene.cameras(), extrinsic, jitter))
    return list(DERIVED)


def fresh_copy(master: Path, target: Path) -> Path:
    """The scene without stored results, metric caches, bench outputs or optimizer runs."""
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(master, target, ignore=shutil.ignore_patterns("results", "cache", "bench", "runs"))
    return target


def executor_args(run: str) -> list[str]:
    kind, _, workers = run.partition("-")
    if kind == "sequential" and not workers:
        return ["--executor", "sequential"]
    if kind in ("process", "ray") and workers.isdigit():
        return ["--executor", kind, "--workers", workers]
    raise SystemExit(f"unknown run {run!r}: sequential, process-N or ray-N")


def values(doc: dict[str, Any]) -> dict[str, Any]:
    return {r["label"]: r["values"] for r in doc["datasets"][0]["rows"]}


def largest_difference(a: dict[str, Any], b: dict[str, Any]) -> float:
    """The largest relative difference between two runs' values (0: identical)."""
    worst = 0.0
    for row, metrics in a.items():
        for metric, poses in metrics.items():
            for pose, x in poses.items():
                y = b.get(row, {}).get(metric, {}).get(pose)
                if x is None or y is None:
                    worst = max(worst, 0.0 if x is y else float("inf"))
                else:
                    worst = max(worst, abs(x - y) / max(abs(x), abs(y), 1e-12))
    return worst


def scaleout(args: argparse.Namespace, results: Results) -> None:
    master = synthetic_scene(args.work, args.preset, SEED)
    poses = ["original", *add_derived(master)]
    runs: dict[str, dict[str, Any]] = {}
    first: dict[str, Any] | None = None
    for run in args.runs:
        folder = args.work / "speed" / run
        scene = fresh_copy(master, folder / master.name)
        cmd = ["bench", str(scene), "--poses", ",".join(poses), "--metrics", args.metrics, "--include-reference",
               "--no-plots", "--no-select", "--out", str(folder / "bench"), *executor_args(run)]
        done = drivepose(cmd + [a for o in args.metric_overrides for a in ("--set", o)])
        first = first if first is not None else values(done.doc)
        stats = done.doc["stats"]
        runs[run] = {"wall_s": done.wall_s, "bench_wall_s": stats["wall_time_s"], "cpu_s": done.cpu_s,
                     "metric_jobs": stats["metric_jobs"], "computed": stats["computed"],
                     "max_relative_difference": largest_difference(first, values(done.doc))}
        print(f"{run:>12}: {done.wall_s:7.1f} s ({stats['computed']} of {stats['metric_jobs']} jobs computed)",
              flush=True)
    base = runs[args.runs[0]]["wall_s"]
    for run, r in runs.items():
        r["speedup"] = base / r["wall_s"]
        print(f"{run:>12}: x{r['speedup']:.2f} over {args.runs[0]}, values within {r['max_relative_difference']:.1e}")
    config = {"question": "scaleout", "preset": args.preset, "seed": SEED, "metrics": args.metrics.split(","),
              "metric_overrides": args.metric_overrides, "runs": args.runs}
    results.put(config, {"pose_sets": [*poses, "ground_truth"], "cores": machine()["cores"], "runs": runs})


# --- optimizer stages ---------------------------------------------------------------------------------------------
def stages(args: argparse.Namespace, results: Results) -> None:
    scene = synthetic_scene(args.work, args.preset, SEED, LEVEL)
    for method in args.methods:
        for threads in args.threads:
            overrides = optimizer_overrides(args.budget, method)
            config = {"question": "stages", "method": method, "preset": args.preset, "seed": SEED, "level": "2:0.2",
                      "budget": args.budget, "overrides": overrides, "threads": threads}
            name = pose_set_name("speed", config)
            env = {} if threads == "auto" else {"OMP_NUM_THREADS": str(threads)}
            done = drivepose(["optimize", str(scene), "--method", method, "--out-poses", name, "--overwrite",
                              *[a for o in overrides for a in ("--set", o)]], env=env)
            record = json.loads(Path(done.doc["record"]).read_text())
            inner = record.get("record") or {}
            numbers = {"wall_s": record["wall_time_s"], "process_wall_s": done.wall_s, "cpu_s": done.cpu_s,
                       "peak_rss_mb": done.peak_rss_mb, "peak_memory_mb": inner.get("peak_memory_mb"),
                       "stage_wall_s": {k: v.get("wall_s") for k, v in (inner.get("stages") or {}).items()}}
            results.put(config, numbers)
            per_stage = ", ".join(f"{k} {v:.0f} s" for k, v in numbers["stage_wall_s"].items() if v is not None)
            print(f"{method} threads={threads}: {numbers['wall_s']:.0f} s; stages: {per_stage or 'none recorded'}",
                  flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "speed")
    (scaleout if args.question == "scaleout" else stages)(args, results)
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
