"""Time against synthetic ground truth: camera time offsets, rolling shutters and raw LiDAR sweeps with MOISST.

```
.venv/bin/python benchmarks/time_offsets.py                        # seeds 0-2, the time-offset cases
.venv/bin/python benchmarks/time_offsets.py --seeds 0 --cases rolling-shutter rolling-shutter-ignored
```
Each case runs on the `default` preset at the accuracy benchmark's level (2 deg / 20 cm extrinsic error, the
preset's drift and jitter), converted once under `--work`:
- `offsets`: every camera captures its images `timing.camera_time_offset_ms` (default 20) or less away from their
  stamps (uniform in +-, one draw per camera); the scene does not promise synchronisation, so `pose.time_offsets`
  `auto` calibrates them. Measured: each camera's error of the estimated offset (ms), and the extrinsic errors.
- `offsets-given`: the `offsets` scene started from `original` with the true offsets (`ground_truth`'s), and
  `pose.time_offsets=off`: what the extrinsics reach where the offsets are known, which separates the cost of
  estimating them from the cost of anything else in the time model; `offsets-not-in-stage-0`: the `offsets` scene
  with `photometric.calibrate_time=false` (stage 0 leaves dt at its start), and `offsets-not-in-stage-0-no-prior`
  the same with `pose.time_prior_weight=0` (whether the prior or the images hold the cameras' common offset);
  `offsets-not-in-stage-0-trajectory-fixed` with the refinement's trajectory fixed at stage 2's
  (`refine.trajectory_lr=0`); `offsets-from-true-offsets`: started from the true offsets with time calibrated
  (whether dt stays at the truth).
- `synchronised-on`: the synchronised scene with `pose.time_offsets=on`: how far the estimates wander from zero
  where the truth is zero, and what calibrating time costs the extrinsics; `synchronised-from-truth`: the same,
  started from `ground_truth`.
- `rolling-shutter` / `rolling-shutter-ignored`: cameras with a 30 ms top-to-bottom readout, with the
  rolling-shutter model and without it (`pose.within_frame_time=false`).
- `lidar-spin` / `lidar-spin-ignored`: sweeps that are not motion-compensated, placed point by point at their
  times on the current trajectory, and taken as instantaneous.
The synchronised, global-shutter, compensated case is `benchmarks/accuracy.py`'s run of the same scene
(`pose.time_offsets` `auto` on a scene whose metadata promises synchronisation: the code path without time); the
case `synchronised` runs it here, so that a case and its baseline can come from one commit. The extrinsic and ATE
ratios are against this file's `synchronised` entry of the seed where it holds one (`against_synchronised.baseline`
"synchronised case"), otherwise against `accuracy.json`'s run ("accuracy.py").

Resumable like accuracy.py: a configuration that `--out` holds is not rerun (`--rerun` reruns it).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from _common import RESULTS, WORK, Results, pose_set_name, synthetic_scene
from accuracy import measure, parse_level

# case -> (synthetic options added to the level's, optimizer overrides)
CASES = {
    "offsets": ({}, []),  # the offset bound is --offset-ms
    "offsets-given": ({}, ["pose.time_offsets=off"]),  # init TRUE_OFFSETS_INIT: the offsets known, not calibrated
    "offsets-not-in-stage-0": ({}, ["photometric.calibrate_time=false"]),  # dt left to stage 1 and the refinement
    # and without the prior on dt: whether the prior or the data holds the cameras' common offset
    "offsets-not-in-stage-0-no-prior": ({}, ["photometric.calibrate_time=false", "pose.time_prior_weight=0"]),
    # and the refinement's trajectory fixed at stage 2's: what holds the common offset once the scans are fixed
    "offsets-not-in-stage-0-trajectory-fixed": ({}, ["photometric.calibrate_time=false", "refine.trajectory_lr=0"]),
    "offsets-from-true-offsets": ({}, []),  # init TRUE_OFFSETS_INIT, time calibrated: does dt stay at the truth?
    "synchronised": ({}, []),  # the accuracy benchmark's run, here at this benchmark's commit: the ratios' baseline
    "synchronised-on": ({}, ["pose.time_offsets=on"]),
    "synchronised-from-truth": ({}, ["pose.time_offsets=on"]),  # init ground_truth (INITS)
    "rolling-shutter": ({"timing.rolling_shutter_ms": 30.0}, []),
    "rolling-shutter-ignored": ({"timing.rolling_shutter_ms": 30.0}, ["pose.within_frame_time=false"]),
    "lidar-spin": ({"timing.lidar_spin": "true"}, []),
    "lidar-spin-ignored": ({"timing.lidar_spin": "true"}, ["pose.within_frame_time=false"]),
}
DEFAULT_CASES = ("offsets", "synchronised-on")
TRUE_OFFSETS_INIT = "original-true-time-offsets"  # `original` with ground truth's time offsets
INITS = {"synchronised-from-truth": "ground_truth",  # the pose set a case starts from (default `original`)
         "offsets-given": TRUE_OFFSETS_INIT, "offsets-from-true-offsets": TRUE_OFFSETS_INIT}
LEVEL = "2:0.2"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(DEFAULT_CASES))
    ap.add_argument("--offset-ms", type=float, default=20.0, help="bound of the cameras' drawn time offsets")
    ap.add_argument("--method", default="moisst")
    ap.add_argument("--out", type=Path, default=RESULTS / "time_offsets.json")
    ap.add_argument("--accuracy", type=Path, default=RESULTS / "accuracy.json",
                    help="the accuracy benchmark's results: the synchronised, switched-off baseline")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--rerun", action="store_true")
    return ap.parse_args(argv)


def scene_options(case: str, offset_ms: float) -> dict[str, Any]:
    options = {**parse_level(LEVEL), **CASES[case][0]}
    if case.startswith("offsets"):
        options["timing.camera_time_offset_ms"] = offset_ms
    return options


def time_errors(scene_path: Path, pose_set: str) -> dict[str, Any]:
    """Per camera: the true offset, the estimate and its error (ms), the run record's standard deviation, and the
    error after stage 0 (the photometric alignment's last level; None where the record has none)."""
    from drivepose import open_scene

    scene = open_scene(scene_path)
    truth, estimate = scene.pose_set("ground_truth"), scene.pose_set(pose_set)
    record = json.loads((scene_path / "runs" / pose_set / "record.json").read_text())
    run = record.get("record") or {}
    reported = run.get("time_offsets") or {}
    init = scene.pose_set(record["init"])
    stage0 = ((((run.get("stages") or {}).get("photometric") or {}).get("log") or [{}])[-1]
              .get("time_corrections_ms") or {})
    out = {}
    for cam in scene.cameras():
        true_ms, est_ms = truth.time_offset_ns(cam) * 1e-6, estimate.time_offset_ns(cam) * 1e-6
        out[cam] = {"true_ms": true_ms, "estimate_ms": est_ms, "error_ms": est_ms - true_ms,
                    "std_ms": (reported.get(cam) or {}).get("std_ms"),
                    "stage0_error_ms": (init.time_offset_ns(cam) * 1e-6 + stage0[cam] - true_ms
                                        if cam in stage0 else None)}
    return out


def drive_motion(scene_path: Path) -> dict[str, Any]:
    """Per subsequence, how the ground-truth drive moves (what separates a time offset from an along-track
    translation: at constant speed on a straight line the two are the same): the rig's mean speed and its spread
    (m/s), the rms of its acceleration along the track (m/s^2) and of its yaw rate (deg/s), from the LiDAR frames."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from drivepose import open_scene

    scene = open_scene(scene_path)
    truth = scene.pose_set("ground_truth")
    stamps = scene.frames(scene.reference_sensor).timestamps_ns
    out = {}
    for sub in scene.subsequences():
        ts = stamps[sub.contains(stamps)]
        T = truth.T_world_from_rig(ts)
        step_s = np.diff(ts) * 1e-9
        speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / step_s
        accel = np.diff(speed) / (0.5 * (step_s[1:] + step_s[:-1]))
        yaw = np.unwrap(Rotation.from_matrix(T[:, :3, :3]).as_euler("ZYX")[:, 0])
        yaw_rate = np.degrees(np.diff(yaw) / step_s)
        out[sub.id] = {"speed_mean_mps": float(speed.mean()), "speed_std_mps": float(speed.std()),
                       "speed_min_mps": float(speed.min()), "speed_max_mps": float(speed.max()),
                       "accel_rms_mps2": float(np.sqrt(np.mean(accel ** 2))),
                       "yaw_rate_rms_dps": float(np.sqrt(np.mean(yaw_rate ** 2)))}
    return out


def baseline(results: Results, accuracy: Path, seed: int) -> tuple[dict[str, Any] | None, str]:
    """(numbers, source) of the synchronised scene of `seed` (moisst, default budget): this benchmark's
    `synchronised` case where `results` holds it, else the accuracy benchmark's run."""
    for e in results.entries:
        c = e["config"]
        if c.get("case") == "synchronised" and c.get("seed") == seed and e["numbers"].get("status") != "failed":
            return e["numbers"], "synchronised case"
    if not accuracy.exists():
        return None, ""
    want = {"method": "moisst", "preset": "default", "seed": seed, "level": LEVEL, "init": "original",
            "budget": "default", "overrides": []}
    for e in json.loads(accuracy.read_text())["entries"]:
        if e["config"] == want and e["numbers"].get("status") != "failed":
            return e["numbers"], "accuracy.py"
    return None, ""


def with_true_offsets(scene_path: Path) -> None:
    """Write TRUE_OFFSETS_INIT into the scene, once: `original` with `ground_truth`'s time offsets."""
    from drivepose import open_scene

    scene = open_scene(scene_path)
    if TRUE_OFFSETS_INIT not in scene.pose_sets():
        start = scene.pose_set("original").copy(name=TRUE_OFFSETS_INIT, method="benchmark: the true time offsets")
        start.time_offsets_ns = dict(scene.pose_set("ground_truth").time_offsets_ns)
        scene.write_pose_set(start)


def measure_case(args: argparse.Namespace, results: Results, scene_path: Path, config: dict[str, Any]
                 ) -> dict[str, Any]:
    if config["init"] == TRUE_OFFSETS_INIT:
        with_true_offsets(scene_path)
    numbers = measure(scene_path, config, args.rerun)
    numbers["time_offsets"] = time_errors(scene_path, pose_set_name(f"bench-{config['method']}", config))
    errors = [abs(v["error_ms"]) for v in numbers["time_offsets"].values()]
    numbers["time_offset_error_ms"] = {"median": sorted(errors)[len(errors) // 2], "max": max(errors)}
    base, source = (baseline(results, args.accuracy, config["seed"])
                    if config["init"] in ("original", TRUE_OFFSETS_INIT) and config["case"] != "synchronised"
                    else (None, ""))
    if base is not None:
        numbers["against_synchronised"] = {
            "rotation_ratio": numbers["extrinsic_rotation_deg"]["after"]["median"]
            / base["extrinsic_rotation_deg"]["after"]["median"],
            "translation_ratio": numbers["extrinsic_translation_cm"]["after"]["median"]
            / base["extrinsic_translation_cm"]["after"]["median"],
            "ate_subsequences_ratio": numbers["ate_subsequences_cm"]["after"] / base["ate_subsequences_cm"]["after"],
            "synchronised_rotation_deg": base["extrinsic_rotation_deg"]["after"]["median"],
            "synchronised_translation_cm": base["extrinsic_translation_cm"]["after"]["median"],
            "synchronised_ate_subsequences_cm": base["ate_subsequences_cm"]["after"], "baseline": source}
    return numbers


def row(config: dict[str, Any], n: dict[str, Any]) -> str:
    head = f"| {config['case']} | {config['seed']} |"
    if n.get("status") == "failed":
        return f"{head} failed: {n['failure']} | | | |"
    offsets = ", ".join(f"{v['true_ms']:+.1f} → {v['estimate_ms']:+.1f}" for v in n["time_offsets"].values())
    ratio = n.get("against_synchronised")
    ratios = f"{ratio['rotation_ratio']:.2f} / {ratio['translation_ratio']:.2f}" if ratio else "n/a"
    if ratio and "ate_subsequences_ratio" in ratio:
        ratios += f" / {ratio['ate_subsequences_ratio']:.2f}"
    if ratio and ratio.get("baseline") == "synchronised case":
        ratios += " (the synchronised case)"
    return (f"{head} {offsets} | {n['time_offset_error_ms']['median']:.2f} ({n['time_offset_error_ms']['max']:.2f}) | "
            f"{n['extrinsic_rotation_deg']['after']['median']:.3f} / "
            f"{n['extrinsic_translation_cm']['after']['median']:.2f} | {ratios} | {n['wall_s']:.0f} |")


HEADER = ("| case | seed | offset true → estimate ms (per camera) | error ms median (max) | ext. rot deg / trans cm "
          "median | ratio to synchronised (rot / trans / ATE per subsequence) | wall s |\n"
          "|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "time_offsets")
    rows = []
    for seed in args.seeds:
        for case in args.cases:
            scene_path = synthetic_scene(args.work, "default", seed, scene_options(case, args.offset_ms))
            overrides = list(CASES[case][1])
            config = {"method": args.method, "preset": "default", "seed": seed, "level": LEVEL,
                      "init": INITS.get(case, "original"),
                      "budget": "default", "overrides": overrides, "case": case, "offset_ms": args.offset_ms}
            entry = results.measured(config, lambda: measure_case(args, results, scene_path, config), args.rerun)
            rows.append(row(config, entry["numbers"]))
            print(rows[-1], flush=True)
        if any(c.startswith("offsets") for c in args.cases):  # the drive that the offsets are estimated on
            scene_path = synthetic_scene(args.work, "default", seed, scene_options("offsets", args.offset_ms))
            config = {"step": "drive", "preset": "default", "seed": seed, "offset_ms": args.offset_ms}
            motion = results.measured(config, lambda: drive_motion(scene_path), args.rerun)["numbers"]
            print(f"seed {seed} drive: " + "; ".join(
                f"{sid} speed {m['speed_mean_mps']:.2f} ± {m['speed_std_mps']:.2f} m/s, acceleration rms "
                f"{m['accel_rms_mps2']:.2f} m/s², yaw rate rms {m['yaw_rate_rms_dps']:.1f} °/s"
                for sid, m in motion.items() if isinstance(m, dict)), flush=True)
    print(f"\n{HEADER}\n" + "\n".join(rows) + f"\n\nresults: {args.out}")
    return 1 if any("failed:" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
