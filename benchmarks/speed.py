"""Speed and scaling: the bench's metric stage with each executor, the optimizers' wall time per stage, and the
photometric objective's cost per evaluation.

```
.venv/bin/python benchmarks/speed.py scaleout --preset default --runs sequential process-1 process-2
.venv/bin/python benchmarks/speed.py stages --methods moisst soac nerfacto kiss-icp --threads auto 1
.venv/bin/python benchmarks/speed.py stages --preset tiny --budget short --methods moisst \
    --out benchmarks/work/speed-tiny.json                              # a smoke run
.venv/bin/python benchmarks/speed.py objective --repeats 10
```
- `objective`: the photometric objective (colour spread, its gradient included) that stage 0 and the refinement
  evaluate at every step, on the `default` scene (seed 0, level 2:0.2) with global shutters, with 30 ms rolling
  shutters (`timing.rolling_shutter_ms=30`, the scene of `time_offsets.py`) and with raw sweeps
  (`timing.lidar_spin=true`), built from `original` with the defaults: without a trajectory correction (stage 0)
  and with a zero one whose residuals train (the refinement). Recorded per scene and stage: CPU seconds per
  evaluation (median of `--repeats`, torch on one thread, so other jobs on the machine barely change it; the wall
  time beside it), observations, and the ratio to the global-shutter scene.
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
import statistics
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
    obj = sub.add_parser("objective", help="the photometric objective's time per evaluation")
    obj.add_argument("--repeats", type=int, default=10)
    for p in (scale, stages):
        p.add_argument("--preset", choices=["default", "tiny"], default="default")
    for p in (scale, stages, obj):  # `objective` compares scenes of the `default` preset only
        p.add_argument("--out", type=Path, default=RESULTS / "speed.json")
        p.add_argument("--work", type=Path, default=WORK)
    return ap.parse_args(argv)


# --- the photometric objective ------------------------------------------------------------------------------------
OBJECTIVE_SCENES = {"global shutter": {}, "rolling shutter 30 ms": {"timing.rolling_shutter_ms": 30.0},
                    "raw sweeps": {"timing.lidar_spin": "true"}}


def objective_seconds(scene_path: Path, refinement: bool, repeats: int) -> dict[str, Any]:
    """Median seconds of one objective evaluation with its backward pass on subsequence 000 from `original`, torch
    on one thread."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _objective_seconds(scene_path, refinement, repeats)
    finally:
        torch.set_num_threads(threads)


def _objective_seconds(scene_path: Path, refinement: bool, repeats: int) -> dict[str, Any]:
    import time

    import torch

    from drivepose import open_scene
    from drivepose.config import load_config
    from drivepose.nerf.data import LidarFilter, SubsequenceData
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings
    from drivepose.nerf.pose import ExtrinsicCorrection, TrajectoryCorrection
    from drivepose_optimizers.moisst.config import Config

    scene = open_scene(scene_path)
    init = scene.pose_set("original")
    cfg = load_config(Config, None, [])
    cameras = [s for s in scene.cameras() if s in init.extrinsics]
    lidars = [s for s in scene.lidars() if s in init.extrinsics]
    data = SubsequenceData(scene, init, scene.subsequences()[0], cameras, lidars, torch.device("cpu"),
                           LidarFilter(dynamic_margin_m=cfg.sampling.dynamic_margin_m), seed=0)
    p = cfg.pose
    trajectory = TrajectoryCorrection(data.knot_tau, p.trajectory_frequencies, p.trajectory_hidden, p.trajectory_layers,
                                      p.translation_unit_m, p.trajectory_rotation_unit_rad) if refinement else None
    settings = (PhotometricSettings.refinement if refinement else PhotometricSettings.alignment)(cfg)
    problem = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=0, trajectory=trajectory)
    corrected = [s for s in [*cameras, *lidars] if s != init.reference_sensor]
    extrinsic = ExtrinsicCorrection(corrected, 1, p.translation_unit_m, p.rotation_unit_rad)
    extrinsic.params.requires_grad_(True)
    problem.update_visibility(extrinsic, 0)
    gain, bias = torch.ones(len(cameras), 3), torch.zeros(len(cameras), 3)
    wall, cpu = [], []
    for _ in range(repeats + 1):  # the first builds the image pyramid's level
        start, start_cpu = time.perf_counter(), time.process_time()
        loss, _ = problem.loss(extrinsic, 0, settings.blur_px[-1], gain, bias)
        (loss + problem.trajectory_prior()).backward()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    # CPU seconds of the one torch thread: what the evaluation costs, whatever else shares the machine
    return {"s_per_evaluation": statistics.median(cpu[1:]), "wall_s_per_evaluation": statistics.median(wall[1:]),
            "observations": int(len(problem.pairs))}


def objective(args: argparse.Namespace, results: Results) -> None:
    for stage, refinement in (("stage 0", False), ("refinement", True)):
        base = None
        for label, options in OBJECTIVE_SCENES.items():
            scene = synthetic_scene(args.work, "default", SEED, {**LEVEL, **options})
            config = {"question": "objective", "scene": label, "stage": stage, "preset": "default", "seed": SEED,
                      "level": "2:0.2", "repeats": args.repeats}
            numbers = objective_seconds(scene, refinement, args.repeats)
            base = base or numbers["s_per_evaluation"]
            numbers["ratio_to_global_shutter"] = numbers["s_per_evaluation"] / base
            results.put(config, numbers)
            print(f"{stage}, {label}: {numbers['s_per_evaluation']:.3f} s per evaluation "
                  f"({numbers['observations']} observations, x{numbers['ratio_to_global_shutter']:.2f})", flush=True)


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
    {"scaleout": scaleout, "stages": stages, "objective": objective}[args.question](args, results)
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
