"""Optimizer accuracy against synthetic ground truth: convert, optimize, compare, for each method, seed and level.

```
.venv/bin/python benchmarks/accuracy.py                                   # every optimizer, seeds 0-2, both levels
.venv/bin/python benchmarks/accuracy.py --methods moisst --seeds 0 --levels 5:0.5
.venv/bin/python benchmarks/accuracy.py --preset tiny --budget short --methods kiss-icp moisst --seeds 0 \
    --levels 2:0.2 --out benchmarks/work/accuracy-tiny.json             # a smoke run, a minute or two
```
For each level (`rotation_deg:translation_m`: the synthetic adapter's exact extrinsic error of every camera,
`extrinsic_rotation_deg` / `extrinsic_translation_m`; the trajectory keeps the preset's drift and jitter) and seed,
`drivepose convert synthetic` makes the scene once under `--work`; then for each method `drivepose optimize` runs
from `--init` (default `original`), with the same seed where the optimizer has one, into pose set
`bench-<method>-<hash of the configuration>`, and
`drivepose.compare` measures the result and the init against `ground_truth` (which the optimizers never read):
extrinsic rotation / translation error of every camera (median, mean, worst), the rig trajectory's ATE after rigid
alignment (whole drive, and per subsequence), RPE, the per-image camera pose error (per-frame poses included), the
per-frame rig spread (non-zero for per-image methods such as nerfacto), wall time per stage from the optimizer's
record, CPU time and peak memory.

Options of the optimizers: `--budget` picks a row of `OPTIMIZER_BUDGETS` (`_common.py`; `default` = each
optimizer's own defaults), `--set KEY=VALUE` adds an option for every method whose config has `KEY`'s section,
`--set METHOD:KEY=VALUE` for one method. Resumable: a configuration (method, preset, seed, level, init, budget,
overrides) that `--out` already holds is not rerun (`--rerun` reruns it; a failed one is always retried), and an
interrupted optimizer resumes from its checkpoints in the scene's run folder.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from _common import (
    RESULTS,
    WORK,
    Results,
    drivepose,
    optimizer_overrides,
    pose_set_name,
    synthetic_scene,
)

METHODS = ("moisst", "soac", "nerfacto", "kiss-icp")
LEVELS = ("2:0.2", "5:0.5")  # the synthetic default preset's error, and a harder one


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--levels", nargs="+", default=list(LEVELS), help="rotation_deg:translation_m")
    ap.add_argument("--preset", choices=["default", "tiny"], default="default")
    ap.add_argument("--budget", default="default", help="a row of OPTIMIZER_BUDGETS in _common.py")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="[METHOD:]KEY=VALUE")
    ap.add_argument("--init", default="original", help="pose set the optimizers start from")
    ap.add_argument("--device", default=None, help="device of the optimizers that have one (cpu, cuda)")
    ap.add_argument("--out", type=Path, default=RESULTS / "accuracy.json")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--rerun", action="store_true", help="rerun configurations the results file holds")
    ap.add_argument("--scenes-only", action="store_true", help="convert the scenes and stop")
    args = ap.parse_args(argv)
    for level in args.levels:
        try:
            parse_level(level)
        except ValueError:
            ap.error(f"--levels {level!r}: write rotation_deg:translation_m, e.g. 2:0.2")
    return args


def parse_level(level: str) -> dict[str, float]:
    rotation, _, translation = level.partition(":")
    return {"extrinsic_rotation_deg": float(rotation), "extrinsic_translation_m": float(translation)}


def method_overrides(args: argparse.Namespace, method: str) -> list[str]:
    """The budget's overrides of `method`, then the `--set` ones that apply to it."""
    out = optimizer_overrides(args.budget, method)
    common = [o for o in args.overrides if ":" not in o.split("=", 1)[0]]
    if common:
        from drivepose.optimization import config_fields
        from drivepose.plugins import load_plugin

        fields = config_fields(load_plugin("optimizer", method).Config)
        out += [o for o in common if o.split("=", 1)[0].split(".")[0] in fields]
    out += [o.split(":", 1)[1] for o in args.overrides if o.split("=", 1)[0].partition(":")[0] == method]
    return out


def run_config(args: argparse.Namespace, method: str, seed: int, level: str) -> dict[str, Any]:
    config = {"method": method, "preset": args.preset, "seed": seed, "level": level, "init": args.init,
              "budget": args.budget, "overrides": method_overrides(args, method)}
    if args.device:
        config["device"] = args.device
    return config


def optimizer_seed(config: dict[str, Any]) -> list[str]:
    """`seed=<the entry's seed>` for an optimizer whose config has a seed: a seed of the benchmark is the scene's
    and the optimizer's (its random draws of rays, points and initialisations), so the spread over seeds covers
    both."""
    from drivepose.optimization import config_fields
    from drivepose.plugins import load_plugin

    return [f"seed={config['seed']}"] if "seed" in config_fields(load_plugin("optimizer", config["method"]).Config) \
        else []


def optimize(scene_path: Path, config: dict[str, Any], rerun: bool) -> dict[str, Any]:
    """Run `drivepose optimize` unless its pose set and record exist; the record and what the run cost."""
    from drivepose import open_scene

    name = pose_set_name(f"bench-{config['method']}", config)
    record_path = scene_path / "runs" / name / "record.json"
    exists = name in open_scene(scene_path).pose_sets()
    cost: dict[str, Any] = {"cpu_s": None, "peak_rss_mb": None}
    if rerun or not exists or not record_path.is_file():
        sets = [a for o in [*optimizer_seed(config), *config["overrides"]] for a in ("--set", o)]
        device = ["--device", config["device"]] if "device" in config else []
        subsequences = ["--subsequences", config["subsequences"]] if "subsequences" in config else []
        run = drivepose(["optimize", str(scene_path), "--method", config["method"], "--init", config["init"],
                         "--out-poses", name, *sets, *device, *subsequences, *(["--overwrite"] if exists else [])])
        cost = {"cpu_s": run.cpu_s, "peak_rss_mb": run.peak_rss_mb}
    return {"name": name, "record": json.loads(record_path.read_text()), **cost}


def pose_errors(scene: Any, estimate: Any, reference: Any) -> dict[str, Any]:
    """Every error of `estimate` against `reference`, from `drivepose.compare`."""
    from drivepose.compare import compare_pose_sets, extrinsic_summary, rig_spread, subsequence_trajectory_errors

    frames = {c: scene.frames(c).timestamps_ns for c in scene.cameras()}
    comparison = compare_pose_sets(estimate, reference, frames_by_sensor=frames)
    extrinsics = {s: v for s, v in comparison["extrinsics"].items() if s != reference.reference_sensor}
    pieces = subsequence_trajectory_errors(estimate.trajectory, reference.trajectory, scene.subsequences())
    per_image = [s for s in comparison["sensors"].values() if s["frames"]]
    spread = rig_spread(estimate, frames).values()
    return {"extrinsics": extrinsics, "summary": extrinsic_summary(extrinsics),
            "ate_m": comparison["trajectory"]["ate_aligned_rmse_m"],
            "ate_subsequences_m": mean([p["ate_aligned_rmse_m"] for p in pieces.values()]),
            "rpe_m": comparison["trajectory"]["rpe_translation_rmse_m"],
            "image_rotation_deg": mean([s["rotation_deg_mean"] for s in per_image]),
            "image_translation_m": mean([s["translation_m_mean"] for s in per_image]),
            "spread_rotation_deg": max(s["rotation_deg_rms"] for s in spread),
            "spread_translation_m": max(s["translation_m_rms"] for s in spread)}


def mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def cm(x: float | None) -> float | None:
    return None if x is None else 100.0 * x


def numbers_of(before: dict[str, Any], after: dict[str, Any], run: dict[str, Any]) -> dict[str, Any]:
    """The results-file summary of one run (deg and cm)."""
    def pair(key: str, scale=lambda x: x) -> dict[str, Any]:
        return {"before": scale(before[key]), "after": scale(after[key])}

    def stats_cm(stats: dict[str, float]) -> dict[str, float]:
        return {k: 100.0 * v for k, v in stats.items()}

    record = run["record"]
    stages = (record.get("record") or {}).get("stages") or {}
    return {
        "extrinsic_rotation_deg": {"before": before["summary"]["rotation_deg"],
                                   "after": after["summary"]["rotation_deg"]},
        "extrinsic_translation_cm": {"before": stats_cm(before["summary"]["translation_m"]),
                                     "after": stats_cm(after["summary"]["translation_m"])},
        "per_camera": {s: {"rotation_deg": v["rotation_deg"], "translation_cm": 100.0 * v["translation_m"]}
                       for s, v in after["extrinsics"].items()},
        "every_camera_better": all(after["extrinsics"][s]["rotation_deg"] < b["rotation_deg"]
                                   and after["extrinsics"][s]["translation_m"] < b["translation_m"]
                                   for s, b in before["extrinsics"].items()),
        "ate_cm": pair("ate_m", cm), "ate_subsequences_cm": pair("ate_subsequences_m", cm),
        "rpe_cm": pair("rpe_m", cm), "image_rotation_deg": pair("image_rotation_deg"),
        "image_translation_cm": pair("image_translation_m", cm),
        "rig_spread_deg": after["spread_rotation_deg"], "rig_spread_cm": cm(after["spread_translation_m"]),
        "wall_s": record["wall_time_s"], "stage_wall_s": {k: v.get("wall_s") for k, v in stages.items()},
        "cpu_s": run["cpu_s"], "peak_rss_mb": run["peak_rss_mb"],
        "peak_memory_mb": (record.get("record") or {}).get("peak_memory_mb"),
        "device": (record.get("record") or {}).get("device"),
    }


def measure(scene_path: Path, config: dict[str, Any], rerun: bool) -> dict[str, Any]:
    from drivepose import open_scene

    run = optimize(scene_path, config, rerun)
    scene = open_scene(scene_path)
    truth = scene.pose_set("ground_truth")
    before = pose_errors(scene, scene.pose_set(config["init"]), truth)
    after = pose_errors(scene, scene.pose_set(run["name"]), truth)
    return numbers_of(before, after, run)


def row(config: dict[str, Any], n: dict[str, Any]) -> str:
    head = f"| {config['method']} | {config['level']} | {config['seed']} |"
    if n.get("status") == "failed":
        return f"{head} failed: {n['failure']} | | | | |"
    r, t, a = n["extrinsic_rotation_deg"], n["extrinsic_translation_cm"], n["ate_cm"]
    return (f"{head} {r['before']['median']:.2f} → {r['after']['median']:.3f} ({r['after']['max']:.3f}) | "
            f"{t['before']['median']:.1f} → {t['after']['median']:.2f} ({t['after']['max']:.2f}) | "
            f"{a['before']:.2f} → {a['after']:.2f} | {n['rig_spread_deg']:.2f} | {n['wall_s']:.0f} |")


HEADER = ("| method | level | seed | ext. rot deg median (max) | ext. trans cm median (max) | ATE cm | "
          "rig spread deg | wall s |\n|---|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "accuracy")
    rows = []
    for level in args.levels:
        for seed in args.seeds:
            scene_path = synthetic_scene(args.work, args.preset, seed, parse_level(level))
            if args.scenes_only:
                print(scene_path)
                continue
            for method in args.methods:
                config = run_config(args, method, seed, level)
                entry = results.measured(config, lambda: measure(scene_path, config, args.rerun), args.rerun)
                rows.append(row(config, entry["numbers"]))
                print(rows[-1], flush=True)
    if rows:
        print(f"\n{HEADER}\n" + "\n".join(rows) + f"\n\nresults: {args.out}")
    return 1 if any("failed:" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
