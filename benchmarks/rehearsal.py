"""Dataset-sized rehearsal: the synthetic drives shaped like KITTI-360, nuScenes, PandaSet and Waymo, end to end.

```
.venv/bin/python benchmarks/rehearsal.py                                  # the whole matrix (resumable)
.venv/bin/python benchmarks/rehearsal.py --presets kitti360 --levels factory --seeds 0 --methods moisst kiss-icp
.venv/bin/python benchmarks/rehearsal.py --presets kitti360 --levels factory --seeds 0 --methods moisst \
    --subsequences all                                                    # the whole drive, for the joins
.venv/bin/python benchmarks/rehearsal.py --presets kitti360-tiny --budget short --out benchmarks/work/rh.json
```
For each preset, calibration level (`factory`: 0.5 deg / 5 cm; `broken`: 2 deg / 20 cm; the synthetic adapter's
`calibration_error`, on top of the preset's trajectory drift and jitter) and seed:
1. `drivepose convert synthetic --preset P --seed S --set calibration_error=L`, once under `--work` (wall time and
   peak RSS recorded): the whole drive for `kitti360` (its three subsequences), the first subsequence and 15 % more
   for the others (`--drive`), with the preset's time effects (`kitti360`: raw sweeps, `waymo`: a 50 ms rolling
   shutter; the scene folder and every configuration carry them, `preset_timing`);
2. `drivepose optimize` with each method on `--subsequences` (default the first, `000`), the seed passed to the
   optimizer as in accuracy.py; true errors from `drivepose.compare` against `ground_truth` (never read by the
   optimizers): per-camera extrinsic rotation / translation, ATE (one rigid alignment per subsequence) and RPE on
   the refined subsequences, and, where several were refined, the whole-drive ATE after one rigid alignment and
   the largest jump of the error at a join between refined subsequences against the frame-to-frame error change
   left inside them;
3. `drivepose bench` with every metric on those subsequences, over `original` and the optimizers' pose sets
   (ground truth shown, never ranked): the paper's table (reprojection, track length, PSNR / SSIM / LPIPS, Prec.,
   P→M, best in bold), the vote's pick and whether it is the truly best pose set.
On `nuscenes`, whose `original` trajectory is planar, kiss-icp runs first and the other methods start from its 6-DoF
trajectory (what `drivepose convert nuscenes --recover-z kiss-icp` does on the real dataset); their true errors are
measured from that start as well as from `original`.
`default` matrix (no `--presets`): every preset at both levels with moisst and kiss-icp on seed 0, and on
`kitti360` at the factory level moisst on seeds 1 and 2, soac and nerfacto on seed 0. Resumable: a configuration the
results file holds is not rerun (`--rerun` reruns; failures are retried); an interrupted optimizer resumes from its
checkpoints and the bench reuses every stored metric result.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from _common import RESULTS, WORK, Results, drivepose
from accuracy import method_overrides, numbers_of, optimize

DATASETS = ("kitti360", "nuscenes", "pandaset", "waymo")
LEVELS = ("factory", "broken")
METHODS = ("moisst", "kiss-icp")
PAPER_METRICS = ("reprojection", "track-length", "psnr", "ssim", "lpips", "prec", "p2m")


# Presets whose `original` trajectory is planar (nuScenes ego poses: no z, roll, pitch): kiss-icp runs first and
# the other methods start from its 6-DoF trajectory, as `drivepose convert nuscenes --recover-z kiss-icp` does.
PLANAR = ("nuscenes", "nuscenes-tiny")


def default_matrix() -> list[tuple[str, str, int, tuple[str, ...]]]:
    """(preset, level, seed, methods) of the issue's plan."""
    plan = [(p, lv, 0, METHODS) for p in DATASETS for lv in LEVELS]
    plan += [("kitti360", "factory", s, ("moisst",)) for s in (1, 2)]
    plan += [("kitti360", "factory", 0, ("soac", "nerfacto"))]
    return plan


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=None, help="synthetic presets (default: the matrix above)")
    ap.add_argument("--levels", nargs="+", choices=LEVELS, default=list(LEVELS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--subsequences", default="000", help="'all' or comma-separated ids, optimized and benched")
    ap.add_argument("--drive", choices=["auto", "full", "first"], default="auto",
                    help="convert the whole drive, or its first subsequence only (auto: whole for kitti360)")
    ap.add_argument("--metrics", default="all", help="bench metrics ('all' or comma-separated)")
    ap.add_argument("--no-bench", action="store_true", help="optimize and measure true errors only")
    ap.add_argument("--budget", default="default", help="a row of OPTIMIZER_BUDGETS in _common.py")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="[METHOD:]KEY=VALUE")
    ap.add_argument("--init", default="original")
    ap.add_argument("--device", default=None, help="device of the optimizers that have one (cpu, cuda)")
    ap.add_argument("--out", type=Path, default=RESULTS / "rehearsal.json")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--rerun", action="store_true")
    ap.add_argument("--scenes-only", action="store_true", help="convert the scenes and stop")
    ap.add_argument("--timing", action="append", default=[], metavar="KEY=VALUE",
                    help="a synthetic `timing.*` switch over the preset's (e.g. lidar_spin=false: compensated sweeps)")
    args = ap.parse_args(argv)
    args.timing = parse_timing(args.timing)
    return args


def plan_of(args: argparse.Namespace) -> list[tuple[str, str, int, tuple[str, ...]]]:
    if args.presets is None:
        return default_matrix()
    return [(p, lv, s, tuple(args.methods)) for p in args.presets for lv in args.levels for s in args.seeds]


# --- 1. the scene -------------------------------------------------------------------------------------------------
def drive_overrides(preset: str, drive: str) -> dict[str, Any]:
    """Synthetic-adapter options of the drive: none for the preset's whole drive, or (`first`) only its first
    subsequence and 15 % more, at the preset's speed and rate (rendering costs what the pixels cost: a third of the
    drive, a third of the time). Values as the command line writes them, so a scene derived later matches."""
    if drive == "full":
        return {}
    from drivepose_adapters.synthetic.config import PRESETS

    p = PRESETS[preset]
    length = min(p["length_m"], 1.15 * p["subsequence_length_m"])
    return {"length_m": float(f"{length:g}"), "frames": round(1 + (p["frames"] - 1) * length / p["length_m"])}


def preset_timing(preset: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The time effects that are on in the scene: the preset's (the synthetic adapter's `DATASET_TIMING`:
    KITTI-360's raw sweeps, Waymo's rolling shutter) with `overrides` (`--timing`) applied. They are part of every
    configuration and of the scene's folder name (`-timed`), so scenes and results made without them are never
    taken for scenes with them; a scene with every effect off is named and keyed as one made before they existed."""
    from drivepose_adapters.synthetic.config import DATASET_TIMING, TIMING_OFF

    timing = {**DATASET_TIMING.get(preset.removesuffix("-tiny"), {}), **(overrides or {})}
    return {k: v for k, v in timing.items() if v != TIMING_OFF.get(k)}


def scene_key(preset: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    timing = preset_timing(preset, overrides)
    return {"timing": timing} if timing else {}


def parse_timing(items: list[str]) -> dict[str, Any]:
    """`--timing KEY=VALUE` items: the synthetic adapter's `timing.*` switches (values parsed as YAML scalars)."""
    import yaml

    from drivepose_adapters.synthetic.config import TIMING_OFF

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in TIMING_OFF:
            raise SystemExit(f"--timing {item!r}: use KEY=VALUE with KEY one of {', '.join(TIMING_OFF)}")
        out[key] = yaml.safe_load(value)
    return out


def drive_of(args: argparse.Namespace, preset: str) -> str:
    """The drive converted for `preset`: `full` or `first` (`--drive auto`: the whole drive for kitti360 only)."""
    return "full" if args.drive == "full" or (args.drive == "auto" and preset == "kitti360") else "first"


def drive_key(args: argparse.Namespace, preset: str) -> dict[str, Any]:
    """The drive in an optimize or bench configuration where it is not the preset's `auto` one (the scenes differ)."""
    drive = drive_of(args, preset)
    return {} if drive == ("full" if preset == "kitti360" else "first") else {"drive": drive}


def convert(args: argparse.Namespace, results: Results, preset: str, level: str, seed: int) -> Path:
    """The scene of (preset, level, seed), converted once; its conversion cost is a results entry. The levels of
    one preset and seed render the same frames (the extrinsic error is drawn from its own random stream and only
    changes `original`): the second level's scene hard-links the first one's frames and gets its own `original`."""
    drive = drive_of(args, preset)
    timing = args.timing
    key = scene_key(preset, timing)
    on = key.get("timing", {})
    suffix = ("" if not on else "-timed" if on == preset_timing(preset)
              else "-" + "-".join(f"{k}{str(v).lower()}" for k, v in sorted(on.items())))
    base = f"{preset}-seed{seed}" + ("" if drive == "full" else "-first") + suffix
    path = (args.work / "scenes" / f"{base}-{level}").resolve()
    config = {"step": "convert", "preset": preset, "level": level, "seed": seed, "drive": drive, **key}
    if (path / "scene.json").is_file():
        return path
    sibling = next((path.with_name(f"{base}-{lv}") for lv in LEVELS
                    if lv != level and (path.with_name(f"{base}-{lv}") / "scene.json").is_file()), None)
    if sibling is not None:
        derive_level(sibling, path, preset, seed, level, drive)
        results.put(config, {"derived_from": sibling.name, **scene_size(path)})
        return path
    run = drivepose(["convert", "synthetic", "--out", str(path), "--overwrite", "--preset", preset,
                     "--seed", str(seed), "--set", f"calibration_error={level}",
                     *[a for k, v in drive_overrides(preset, drive).items() for a in ("--set", f"{k}={v}")],
                     *[a for k, v in timing.items() for a in ("--set", f"timing.{k}={str(v).lower()}")]])
    results.put(config, {"wall_s": run.wall_s, "cpu_s": run.cpu_s, "peak_rss_mb": run.peak_rss_mb,
                         **scene_size(path)})
    return path


def derive_level(sibling: Path, path: Path, preset: str, seed: int, level: str, drive: str) -> None:
    """`path` = `sibling` with the frames hard-linked and `original` drawn at calibration level `level` (the
    generator without rendering); checks that the ground truth is the sibling's."""
    import json
    import os
    import shutil

    import numpy as np

    from drivepose import open_scene
    from drivepose.atomic import write_json
    from drivepose.format.v1 import write_pose_set
    from drivepose.geometry import se3
    from drivepose_adapters.synthetic.adapter import build
    from drivepose_adapters.synthetic.config import Config, resolve

    model = build(resolve(Config(preset=preset, seed=seed, calibration_error=level,
                                 **drive_overrides(preset, drive))))
    truth = open_scene(sibling).pose_set("ground_truth")
    if not np.array_equal(truth.trajectory.T_world_from_x, model.ground_truth.trajectory.T_world_from_x):
        raise SystemExit(f"{sibling}: its ground truth is not the generator's any more; convert again")
    partial = path.with_name(path.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    def link_frames(source: str, target: str) -> None:  # frames are read-only: link them; copy caches and the rest
        (os.link if "sensors" in Path(source).relative_to(sibling).parts else shutil.copy2)(source, target)

    shutil.copytree(sibling, partial, copy_function=link_frames, ignore=shutil.ignore_patterns("runs", "bench"))
    write_pose_set(partial / "pose_sets" / "original", model.original, overwrite=True)
    meta = json.loads((partial / "scene.json").read_text())
    synthetic = meta["metadata"]["synthetic"]
    synthetic["config"].update(calibration_error=level, extrinsic_rotation_deg=model.config.extrinsic_rotation_deg,
                               extrinsic_translation_m=model.config.extrinsic_translation_m)
    for name, delta in model.extrinsic_deltas.items():
        rot, trans = se3.relative_error(delta, np.eye(4))
        synthetic["perturbation"]["extrinsics"][name] = {"T_delta": delta.tolist(), "rotation_deg": float(rot),
                                                         "translation_m": float(trans)}
    write_json(partial / "scene.json", meta)  # a new file: the sibling's scene.json is not touched
    os.replace(partial, path)


def scene_size(path: Path) -> dict[str, Any]:
    from drivepose import open_scene

    scene = open_scene(path)
    cams = scene.cameras()
    return {"cameras": len(cams), "images": sum(len(scene.frames(c).timestamps_ns) for c in cams),
            "megapixels": sum(scene.sensors[c].width * scene.sensors[c].height * len(scene.frames(c).timestamps_ns)
                              for c in cams) / 1e6,
            "sweeps": len(scene.frames(scene.reference_sensor).timestamps_ns),
            "subsequences": [s.id for s in scene.subsequences()],
            "disk_mb": sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6}


# --- 2. the optimizers and their true errors ----------------------------------------------------------------------
def refined_ids(scene: Any, subsequences: str) -> list[str]:
    ids = [s.id for s in scene.subsequences()]
    return ids if subsequences == "all" else [i for i in ids if i in subsequences.split(",")]


def true_errors(scene: Any, estimate: Any, truth: Any, ids: list[str]) -> dict[str, Any]:
    """Extrinsics, and the trajectory on the refined subsequences (ATE per subsequence, RPE; whole-drive ATE and the
    joins where several were refined), in the units of accuracy.py."""
    import numpy as np

    from drivepose.compare import compare_pose_sets, extrinsic_summary, subsequence_trajectory_errors
    from drivepose.model import Trajectory

    frames = {c: scene.frames(c).timestamps_ns for c in scene.cameras()}
    comparison = compare_pose_sets(estimate, truth, frames_by_sensor=frames)
    extrinsics = {s: v for s, v in comparison["extrinsics"].items() if s != truth.reference_sensor}
    subs = [s for s in scene.subsequences() if s.id in ids]
    pieces = subsequence_trajectory_errors(estimate.trajectory, truth.trajectory, subs)
    out = {"extrinsics": extrinsics, "summary": extrinsic_summary(extrinsics),
           "ate_subsequences_m": float(np.mean([p["ate_aligned_rmse_m"] for p in pieces.values()])),
           "rpe_m": float(np.mean([p["rpe_translation_rmse_m"] for p in pieces.values()])),
           "per_subsequence": {k: {"ate_cm": 100 * p["ate_aligned_rmse_m"], "rpe_cm": 100 * p["rpe_translation_rmse_m"]}
                               for k, p in pieces.items()}}
    if len(subs) > 1:
        t = estimate.trajectory.timestamps_ns
        inside = np.zeros(len(t), bool)
        for s in subs:
            inside |= s.contains(t)
        drive = Trajectory(t[inside], estimate.trajectory.T_world_from_x[inside])
        out["whole_drive"] = whole_drive_errors(drive, truth.trajectory, subs)
    return out


def whole_drive_errors(estimate: Any, reference: Any, subsequences: list[Any]) -> dict[str, float]:
    """ATE after one rigid alignment of the refined part of the drive, and the joins: the change of the position
    error between the last frame of a subsequence and the first of the next, against the frame-to-frame change
    inside the subsequences (what the per-frame jitter leaves: its rms, 95th percentile and maximum, the fair
    match for the largest of a few joins)."""
    import numpy as np

    from drivepose.compare import align_poses

    t = estimate.timestamps_ns
    T_ref = reference.at(t, outside="clamp")
    T_est = align_poses(estimate.T_world_from_x, T_ref) @ estimate.T_world_from_x
    err = T_est[:, :3, 3] - T_ref[:, :3, 3]
    step = np.linalg.norm(np.diff(err, axis=0), axis=1)
    piece = np.full(len(t), -1)
    for k, s in enumerate(subsequences):
        piece[s.contains(t)] = k
    join = piece[1:] != piece[:-1]
    inside = step[~join] if (~join).any() else np.zeros(1)
    return {"ate_m": float(np.sqrt((err ** 2).sum(1).mean())),
            "join_jump_max_m": float(step[join].max()) if join.any() else 0.0,
            "step_inside_rms_m": float(np.sqrt((inside ** 2).mean())),
            "step_inside_p95_m": float(np.percentile(inside, 95)),
            "step_inside_max_m": float(inside.max()),
            "joins": int(join.sum())}


def measure_method(args: argparse.Namespace, scene_path: Path, config: dict[str, Any]) -> dict[str, Any]:
    from drivepose import open_scene

    run = optimize(scene_path, config, args.rerun)
    scene = open_scene(scene_path)
    truth = scene.pose_set("ground_truth")
    ids = refined_ids(scene, config["subsequences"])
    before = true_errors(scene, scene.pose_set(config["init"]), truth, ids)
    after = true_errors(scene, scene.pose_set(run["name"]), truth, ids)
    numbers = numbers_of({**before, "ate_m": before["ate_subsequences_m"], **_no_images()},
                         {**after, "ate_m": after["ate_subsequences_m"], **_no_images()}, run)
    for k in ("ate_cm", "image_rotation_deg", "image_translation_cm", "rig_spread_deg", "rig_spread_cm"):
        numbers.pop(k, None)
    numbers["pose_set"] = run["name"]
    if config["init"] != "original":  # a chained start (kiss-icp first): the original's errors too
        original = true_errors(scene, scene.pose_set("original"), truth, ids)
        numbers["original"] = {"extrinsic_rotation_deg": original["summary"]["rotation_deg"]["median"],
                               "extrinsic_translation_cm": 100 * original["summary"]["translation_m"]["median"],
                               "ate_subsequences_cm": 100 * original["ate_subsequences_m"]}
    numbers["per_subsequence"] = {"before": before["per_subsequence"], "after": after["per_subsequence"]}
    if "whole_drive" in after:
        numbers["whole_drive"] = {"before": _cm(before["whole_drive"]), "after": _cm(after["whole_drive"])}
    return numbers


def pose_set_lost(results: Results, config: dict[str, Any], scene_path: Path) -> bool:
    """Whether the stored run of `config` wrote a pose set that its scene no longer holds (the scene was converted
    again): the bench needs it, so the run is measured again."""
    from drivepose import open_scene

    stored = results.find(config)
    name = stored["numbers"].get("pose_set") if stored else None
    return name is not None and name not in open_scene(scene_path).pose_sets()


def _no_images() -> dict[str, Any]:
    return {"image_rotation_deg": None, "image_translation_m": None, "spread_rotation_deg": None,
            "spread_translation_m": None}


def _cm(d: dict[str, float]) -> dict[str, float]:
    return {(k[:-2] + "_cm" if k.endswith("_m") else k): (100 * v if k.endswith("_m") else v) for k, v in d.items()}


# --- 3. the bench -------------------------------------------------------------------------------------------------
def bench(args: argparse.Namespace, scene_path: Path, poses: list[str], out: Path) -> dict[str, Any]:
    cmd = ["bench", str(scene_path), "--poses", ",".join(poses), "--metrics", args.metrics, "--include-reference",
           "--subsequences", args.subsequences, "--no-select", "--out", str(out)]
    run = drivepose(cmd)
    return {"doc": run.doc, "wall_s": run.wall_s, "cpu_s": run.cpu_s, "peak_rss_mb": run.peak_rss_mb}


def bench_numbers(result: dict[str, Any], names: dict[str, str]) -> dict[str, Any]:
    """The paper's table (mean over the benched subsequences) and the votes, with pose sets named by method."""
    from drivepose.bench.truth import TRUE_ERROR

    doc = result["doc"]
    data = doc["datasets"][0]
    label = {v: k for k, v in names.items()}
    mean = data["mean"]["values"]
    columns = ["original", *names.values(), "ground_truth"]
    table = {m: {label.get(c, c): mean.get(m, {}).get(c) for c in columns} for m in mean if m in PAPER_METRICS}
    unavailable = {m: info.get("unavailable") for m, info in doc["metrics"].items() if info.get("unavailable")}
    votes = {v["subsequence"]: {"winner": label.get(v["winner"], v["winner"]),
                                "truly_best": "/".join(label.get(b, b) for b in (v.get("truly_best") or "").split("/")
                                                       if b),
                                "decided_by": v["decided_by"]} for v in data["vote"]}
    return {"table": table, "higher_is_better": {m: doc["metrics"][m]["higher_is_better"] for m in table},
            "true_error_m": {label.get(c, c): mean.get(TRUE_ERROR, {}).get(c) for c in columns},
            "unavailable": unavailable, "votes": votes,
            "vote_picked_truly_best": all(v["winner"] in v["truly_best"].split("/") for v in votes.values()),
            "wall_s": result["wall_s"], "cpu_s": result["cpu_s"], "peak_rss_mb": result["peak_rss_mb"]}


# --- the report ---------------------------------------------------------------------------------------------------
def paper_table(n: dict[str, Any]) -> str:
    """Markdown: one row per pose set, the paper's metric columns, best (among the candidates) in bold."""
    metrics = [m for m in PAPER_METRICS if m in n["table"]]
    rows = list(next(iter(n["table"].values())).keys()) if n["table"] else []
    lines = ["| pose set | " + " | ".join(metrics) + " | true error m |", "|---" * (len(metrics) + 2) + "|"]
    for r in rows:
        cells = []
        for m in metrics:
            v = n["table"][m].get(r)
            cand = {k: x for k, x in n["table"][m].items() if k != "ground_truth" and x is not None}
            best = (max if n["higher_is_better"][m] else min)(cand.values()) if cand else None
            text = "-" if v is None else f"{v:.4g}"
            cells.append(f"**{text}**" if v is not None and v == best and r != "ground_truth" else text)
        te = n["true_error_m"].get(r)
        lines.append(f"| {r} | " + " | ".join(cells) + f" | {'-' if te is None else f'{te:.4f}'} |")
    return "\n".join(lines)


def method_row(preset: str, level: str, seed: int, method: str, n: dict[str, Any]) -> str:
    head = f"| {preset} | {level} | {seed} | {method} |"
    if n.get("status") == "failed":
        return f"{head} failed: {n['failure']} | | | |"
    r, t, a = n["extrinsic_rotation_deg"], n["extrinsic_translation_cm"], n["ate_subsequences_cm"]
    whole = n.get("whole_drive")
    joins = (f"{whole['before']['ate_cm']:.1f} → {whole['after']['ate_cm']:.1f} (join ≤ "
             f"{whole['after']['join_jump_max_cm']:.2f}, step {step_inside(whole['after'])})" if whole else "-")
    return (f"{head} {r['before']['median']:.2f} → {r['after']['median']:.3f} ({r['after']['max']:.3f}) | "
            f"{t['before']['median']:.1f} → {t['after']['median']:.2f} ({t['after']['max']:.2f}) | "
            f"{a['before']:.2f} → {a['after']:.2f} | {joins} | {'yes' if n['every_camera_better'] else 'no'} | "
            f"{n['wall_s']:.0f} | {n['peak_rss_mb'] or 0:.0f} |")


def step_inside(w: dict[str, float]) -> str:
    """The frame-to-frame change inside the subsequences: rms, and p95 / max where measured."""
    if "step_inside_max_cm" not in w:
        return f"rms {w['step_inside_rms_cm']:.2f}"
    return f"rms {w['step_inside_rms_cm']:.2f}, p95 {w['step_inside_p95_cm']:.2f}, max {w['step_inside_max_cm']:.2f}"


HEADER = ("| preset | level | seed | method | ext. rot deg median (max) | ext. trans cm median (max) | "
          "ATE cm per subsequence | whole-drive ATE cm | every camera better | wall s | peak RSS MB |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "rehearsal")
    rows, tables, failed = [], [], False
    for preset, level, seed, methods in plan_of(args):
        scene_path = convert(args, results, preset, level, seed)
        if args.scenes_only:
            print(scene_path, flush=True)
            continue
        names = {}
        if preset in PLANAR and "kiss-icp" in methods:
            methods = ("kiss-icp", *[m for m in methods if m != "kiss-icp"])
        for method in methods:
            init = args.init
            if preset in PLANAR and method != "kiss-icp" and "kiss-icp" in names:
                init = names["kiss-icp"]
            config = {"step": "optimize", "method": method, "preset": preset, "level": level, "seed": seed,
                      "subsequences": args.subsequences, "init": init, "budget": args.budget,
                      "overrides": method_overrides(args, method), **({"device": args.device} if args.device else {}),
                      **scene_key(preset, args.timing), **drive_key(args, preset)}
            entry = results.measured(config, lambda: measure_method(args, scene_path, config),
                                     args.rerun or pose_set_lost(results, config, scene_path))
            failed |= entry["numbers"].get("status") == "failed"
            if "pose_set" in entry["numbers"]:
                names[method] = entry["numbers"]["pose_set"]
            rows.append(method_row(preset, level, seed, method, entry["numbers"]))
            print(rows[-1], flush=True)
        if args.no_bench or not names:
            continue
        config = {"step": "bench", "preset": preset, "level": level, "seed": seed, "subsequences": args.subsequences,
                  "metrics": args.metrics, "pose_sets": names, **scene_key(preset, args.timing),
                  **drive_key(args, preset)}
        out = args.work / "bench" / f"rehearsal-{scene_path.name}"
        entry = results.measured(
            config, lambda: bench_numbers(bench(args, scene_path, ["original", *names.values()], out), names),
            args.rerun)
        n = entry["numbers"]
        if n.get("status") == "failed":
            failed = True
            tables.append(f"{preset} {level} seed {seed}: bench failed: {n['failure']}")
        else:
            tables.append(f"{preset} {level} seed {seed} (subsequences {args.subsequences}; vote "
                          f"{'picked' if n['vote_picked_truly_best'] else 'missed'} the truly best)\n\n"
                          + paper_table(n))
        print(tables[-1], flush=True)
    if rows:
        print(f"\n{HEADER}\n" + "\n".join(rows))
    for t in tables:
        print("\n" + t)
    print(f"\nresults: {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
