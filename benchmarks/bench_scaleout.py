"""Speed-up of the bench's parallel executors: the same `drivepose bench` (metric stage) with 1 and 2 workers.

```
.venv/bin/python benchmarks/bench_scaleout.py --preset tiny                      # ~2-4 min on the loaded 2-core CPU
.venv/bin/python benchmarks/bench_scaleout.py --scene /tmp/scenes/default --runs sequential process-1 process-2
.venv/bin/python benchmarks/bench_scaleout.py --preset tiny --runs process-1 process-2 ray-1 ray-2
```
A synthetic scene (generated under `--out` once, or `--scene` PATH) gets three pose sets derived from
`ground_truth` (cameras off by 1 deg / 10 cm; every rig pose jittered by 0.2 deg / 5 cm; both), so the bench
scores `original` + 3 pose sets + the reference on every subsequence with `--metrics` (default: the four
geometric metrics). Every run starts from a fresh copy of the scene with no stored result and no metric cache
(COLMAP features included), so each run does exactly the same work; runs: `sequential` (in this process),
`process-N` (`ProcessExecutor(workers=N)`), `ray-N` (a local Ray instance with N CPUs, started and shut down in
the run; its start-up is part of the time). Printed: wall time per run, the speed-up of each run over the first,
and how far each run's leaderboard values are from the first run's (largest relative difference per metric;
measured: <= 1.2e-15, float rounding); `--json` (default
benchmarks/results/bench_scaleout.json) keeps it all.
The machine is shared: a ratio from one run is indicative only.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from drivepose import open_scene
from drivepose.geometry import se3


def make_scene(preset: str, out: Path) -> Path:
    from drivepose.progress import NullProgress
    from drivepose_adapters.synthetic import SyntheticAdapter

    path = out / f"synthetic-{preset}"
    if not (path / "scene.json").is_file():
        SyntheticAdapter(SyntheticAdapter.Config(preset=preset, seed=0)).convert(None, None, path, NullProgress())
    return path


def add_pose_sets(path: Path) -> list[str]:
    """Pose sets derived from ground truth (fixed seed): extrinsic error, trajectory jitter, both."""
    scene = open_scene(path)
    gt = scene.pose_set("ground_truth")
    made = []
    for name, ext, jitter in (("extrinsic-1x", True, False), ("trajectory-1x", False, True), ("both-1x", True, True)):
        made.append(name)
        if name in scene.pose_sets():
            continue
        rng = np.random.default_rng(7)
        ps = gt.copy(name=name, method="bench_scaleout perturbation")
        if ext:
            for sensor in scene.cameras():
                ps.extrinsics[sensor] = ps.extrinsics[sensor] @ se3.random_perturbation(rng, 1.0, 0.10)
        if jitter:
            T = ps.trajectory.T_world_from_x
            for i in range(len(T)):
                T[i] = T[i] @ se3.random_perturbation(rng, 0.2, 0.05)
        scene.write_pose_set(ps)
    return made


def fresh_copy(master: Path, work: Path) -> Path:
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(master, work, symlinks=True, ignore=shutil.ignore_patterns("results", "cache", "bench"))
    return work


def executor_for(run: str):
    from drivepose.bench.executors import ProcessExecutor, RayExecutor, SequentialExecutor

    if run == "sequential":
        return SequentialExecutor()
    kind, _, n = run.partition("-")
    if kind == "process":
        return ProcessExecutor(workers=int(n))
    if kind == "ray":
        return RayExecutor(workers=int(n))
    raise SystemExit(f"unknown run {run!r}: sequential, process-N or ray-N")


def values(doc: dict) -> dict:
    return {r["label"]: r["values"] for r in doc["datasets"][0]["rows"]}


def differences(a: dict, b: dict) -> dict[str, float]:
    """Per metric, the largest relative difference between two runs' values (0 = identical)."""
    out: dict[str, float] = {}
    for row, metrics in a.items():
        for metric, poses in metrics.items():
            for pose, x in poses.items():
                y = b.get(row, {}).get(metric, {}).get(pose)
                if x is None or y is None:
                    d = 0.0 if x is y else float("inf")
                else:
                    d = abs(x - y) / max(abs(x), abs(y), 1e-12)
                out[metric] = max(out.get(metric, 0.0), d)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="tiny", help="synthetic preset of the generated scene")
    parser.add_argument("--scene", type=Path, help="use this scene (with ground_truth) instead of generating one")
    parser.add_argument("--metrics", default="reprojection,track-length,p2m,prec")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="metric.key=value")
    parser.add_argument("--runs", nargs="+", default=["process-1", "process-2"])
    parser.add_argument("--out", type=Path, default=Path("/tmp/drivepose-bench-scaleout"),
                        help="scenes and work copies (large)")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/bench_scaleout.json"))
    args = parser.parse_args(argv)

    from drivepose.bench.executors import available_cores
    from drivepose.bench.runner import run_bench
    from drivepose.bench.spec import from_cli

    args.out.mkdir(parents=True, exist_ok=True)
    master = args.scene.resolve() if args.scene else make_scene(args.preset, args.out)
    derived = add_pose_sets(master)
    poses = ",".join(["original", *derived])
    report = {"scene": str(master), "metrics": args.metrics, "pose_sets": poses, "cores": available_cores(),
              "load_average_before": os.getloadavg(), "runs": []}
    first_values = None
    for run in args.runs:
        work = fresh_copy(master, args.out / "work" / master.name)
        spec = from_cli([work], poses, args.metrics, "all", args.out / "work" / "bench", plots=False, select=False,
                        metric_overrides=list(args.overrides))
        executor = executor_for(run)
        t0 = time.perf_counter()
        with executor:
            doc = run_bench(spec, executor=executor)
        wall = time.perf_counter() - t0
        same = first_values is None or values(doc) == first_values
        diff = differences(first_values, values(doc)) if first_values is not None else {}
        first_values = first_values if first_values is not None else values(doc)
        entry = {"run": run, "wall_s": round(wall, 2), "metric_jobs": doc["stats"]["metric_jobs"],
                 "computed": doc["stats"]["computed"], "same_values_as_first": same,
                 "max_relative_difference_to_first": diff, "load_average_after": os.getloadavg(),
                 "values": values(doc)}
        report["runs"].append(entry)
        print(f"{run:>12}: {wall:7.1f} s  ({entry['computed']} of {entry['metric_jobs']} metric jobs computed; "
              f"same values as {args.runs[0]}: {same}"
              + ("" if same else ", largest relative difference " + ", ".join(f"{m} {d:.2g}" for m, d in diff.items()))
              + ")", flush=True)
    base = report["runs"][0]["wall_s"]
    print(f"\nspeed-up over {args.runs[0]} ({available_cores()} cores, load average before "
          f"{report['load_average_before'][0]:.1f}):")
    for entry in report["runs"]:
        entry["speedup"] = round(base / entry["wall_s"], 2)
        print(f"  {entry['run']:>12}: x{entry['speedup']:.2f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    # Values may differ in the last bits between fresh runs (float rounding), so the check is the printed
    # relative difference, not equality.
    worst = max((d for e in report["runs"] for d in e["max_relative_difference_to_first"].values()), default=0.0)
    return 0 if worst < 1e-6 else 1


if __name__ == "__main__":
    sys.exit(main())
