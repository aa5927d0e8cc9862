"""Sensitivity of the ground-truth-free metrics (reprojection, track-length, p2m, prec; psnr, ssim, lpips) to known
pose errors.

```
.venv/bin/python benchmarks/metrics_sensitivity.py --preset default --out out/metrics_sensitivity
.venv/bin/python benchmarks/metrics_sensitivity.py --preset tiny --seeds 1 --series extrinsic
.venv/bin/python benchmarks/metrics_sensitivity.py --preset default --seeds 1 --series extrinsic \
    --metrics psnr,ssim,lpips --units 000,001 --nvs-set iterations=400
```
`--metrics` picks the metrics (default: the four geometric ones; the NVS metrics `psnr`, `ssim`, `lpips` fit one
neural field per pose set and unit, ~1-3 min each on the default preset, so they are opt-in), `--units` the
evaluation units (`all` = whole scene, or subsequence ids), `--set metric.key=value` any metric option and
`--nvs-set key=value` one option for each selected NVS metric (they share their fit only with equal fit options).
A metric that cannot run here (e.g. `lpips` without its backbone weights) is reported with its reason and left
out of the checks.
On a synthetic scene (generated once under `--out`, reused on rerun) it writes pose sets derived from
`ground_truth`:
- `extrinsic` series: every camera extrinsic `T_rig_from_camera @ Delta`, Delta rotating by exactly level x 1 deg
  and translating by level x 10 cm (directions drawn per seed, the same for every level), levels 0.5, 1, 2;
- `trajectory` series: every rig pose `T_world_from_rig @ Delta_i` with an independent Delta_i per LiDAR sweep of
  level x (0.2 deg, 5 cm) (jitter; LiDAR and cameras move together);
then scores every pose set on the whole scene and on each subsequence, with the metric plugins called exactly as
`drivepose evaluate` calls them (same cache layout `SCENE/cache/metrics/`). Printed: the values per level (mean
over seeds), whether ground truth is best and each metric monotonic in the level, the Spearman correlation of
each metric with the true pose error, and the time per pose set of each metric (the first metric of a shared
computation pays for it: reprojection for the triangulation, p2m for mesh + LiDAR). `<out>/metrics_<preset>.json`
keeps everything. True pose error of a pose set: mean over the evaluated camera images of
`translation error (m) + 0.1 m/deg x rotation error (deg)` of `T_world_from_camera` against ground truth.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from drivepose import open_scene
from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory
from drivepose.progress import NullProgress

METRICS = ("reprojection", "track-length", "p2m", "prec")  # the default selection
NVS_METRICS = ("psnr", "ssim", "lpips")
LEVELS = (0.5, 1.0, 2.0)
SERIES = {"extrinsic": (1.0, 0.10), "trajectory": (0.2, 0.05)}  # (deg, m) at level 1
M_PER_DEG = 0.1


def make_scene(preset: str, out: Path) -> Path:
    from drivepose_adapters.synthetic import SyntheticAdapter

    path = out / f"synthetic-{preset}"
    if (path / "scene.json").is_file():
        return path
    t0 = time.perf_counter()
    # moving cars are masked in the images; their LiDAR points are dropped at conversion
    SyntheticAdapter(SyntheticAdapter.Config(preset=preset, seed=0, remove_dynamic_points=True)).convert(
        None, None, path, NullProgress())
    print(f"generated {path} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return path


def perturbed(scene, gt: PoseSet, series: str, level: float, seed: int) -> PoseSet:
    angle, dist = SERIES[series]
    name = f"{series}-{level:g}x-s{seed}"
    rng = np.random.default_rng([seed, 17])
    if series == "extrinsic":
        ext = {s: T @ se3.random_perturbation(rng, angle * level, dist * level) if scene.sensors[s].kind == "camera"
               else T.copy() for s, T in gt.extrinsics.items()}
        return PoseSet(name, gt.reference_sensor, ext, gt.trajectory, metadata={"benchmark": series, "level": level})
    deltas = np.stack([se3.random_perturbation(rng, angle * level, dist * level) for _ in range(len(gt.trajectory))])
    traj = Trajectory(gt.trajectory.timestamps_ns, gt.trajectory.T_world_from_x @ deltas)
    return PoseSet(name, gt.reference_sensor, {k: v.copy() for k, v in gt.extrinsics.items()}, traj,
                   metadata={"benchmark": series, "level": level})


def true_error(scene, poses: PoseSet, gt: PoseSet, subsequence) -> dict:
    rot, trans = [], []
    for cam in scene.cameras():
        t = scene.frames(cam).timestamps_ns
        t = t[(t >= gt.trajectory.start_ns) & (t <= gt.trajectory.end_ns)]
        if subsequence is not None:
            t = t[subsequence.contains(t)]
        r, d = se3.relative_error(poses.T_world_from_sensor(cam, t), gt.T_world_from_sensor(cam, t))
        rot.append(r)
        trans.append(d)
    rot, trans = np.concatenate(rot), np.concatenate(trans)
    return {"rot_deg": float(rot.mean()), "trans_m": float(trans.mean()),
            "combined": float(trans.mean() + M_PER_DEG * rot.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="default", choices=["tiny", "default"])
    ap.add_argument("--out", type=Path, default=Path("out/metrics_sensitivity"))
    ap.add_argument("--seeds", type=int, default=2, help="perturbation draws per level")
    ap.add_argument("--series", default="extrinsic,trajectory")
    ap.add_argument("--fresh", action="store_true", help="clear the metric caches and pose sets first")
    ap.add_argument("--metrics", default=",".join(METRICS), help="comma-separated metric names")
    ap.add_argument("--units", default=None, help="comma-separated units: all (whole scene) and/or subsequence "
                    "ids; default every one")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="METRIC.KEY=VALUE")
    ap.add_argument("--nvs-set", action="append", default=[], metavar="KEY=VALUE",
                    help="an option for each selected NVS metric (psnr, ssim, lpips)")
    ap.add_argument("--tag", default=None, help="JSON file suffix (default: derived from the metrics)")
    args = ap.parse_args(argv)
    names = [m for m in args.metrics.split(",") if m]

    from drivepose.evaluation.runner import metric_workdir, prepare_metrics

    args.out.mkdir(parents=True, exist_ok=True)
    path = make_scene(args.preset, args.out)
    if args.fresh:
        shutil.rmtree(path / "cache", ignore_errors=True)
    scene = open_scene(path)
    gt = scene.pose_set("ground_truth")
    series = [s for s in args.series.split(",") if s]
    sets: list[tuple[str, float, PoseSet]] = [("ground_truth", 0.0, gt)]
    for s in series:
        for level in LEVELS:
            for seed in range(args.seeds):
                ps = perturbed(scene, gt, s, level, seed)
                scene.write_pose_set(ps, overwrite=True)
                sets.append((s, level, scene.pose_set(ps.name)))
    overrides = list(args.overrides) + [f"{m}.{kv}" for kv in args.nvs_set for m in names if m in NVS_METRICS]
    metrics = {pm.name: pm for pm in prepare_metrics(",".join(names), overrides=overrides)}
    for name, pm in list(metrics.items()):
        if pm.unavailable:
            print(f"{name}: unavailable here ({pm.unavailable})", file=sys.stderr)
            del metrics[name]
    units = [None, *scene.subsequences()]
    if args.units:
        wanted = [u for u in args.units.split(",") if u]
        units = [u for u in units if (u.id if u is not None else "all") in wanted]
    rows = []
    t_start = time.perf_counter()
    for unit in units:
        uid = unit.id if unit is not None else "all"
        for s, level, ps in sets:
            row = {"unit": uid, "series": s, "level": level, "pose_set": ps.name,
                   "true_error": true_error(scene, ps, gt, unit), "values": {}, "seconds": {}, "details": {}}
            for name, pm in metrics.items():
                workdir = metric_workdir(scene.path, name)
                workdir.mkdir(parents=True, exist_ok=True)
                t0 = time.perf_counter()
                mv = pm.instance.evaluate(scene, ps, unit, workdir, NullProgress())
                row["seconds"][name] = time.perf_counter() - t0
                row["values"][name] = mv.value
                row["details"][name] = mv.details
                if mv.value is None:
                    row["details"][name] = {**(mv.details or {}), "reason": mv.reason}
            rows.append(row)
            print(f"{uid:>4} {ps.name:<24} " + " ".join(_fmt(n, row) for n in metrics), file=sys.stderr)
    total = time.perf_counter() - t_start
    unavailable = {n: next(r["details"][n].get("reason") for r in rows if r["values"][n] is None)
                   for n in metrics if any(r["values"][n] is None for r in rows)}
    for n, reason in unavailable.items():
        print(f"{n}: unavailable on some pose sets, left out of the checks ({reason})", file=sys.stderr)
    scored = {n: pm for n, pm in metrics.items() if n not in unavailable}
    report = summarise(rows, scored, series)
    report["unavailable"] = unavailable
    feats = rows[0]["details"]["reprojection"].get("features", {}) if "reprojection" in scored else {}
    doc = {"preset": args.preset, "scene": str(path), "seeds": args.seeds, "series": {s: SERIES[s] for s in series},
           "levels": LEVELS, "metrics": list(metrics), "overrides": overrides, "rows": rows, "summary": report,
           "features": feats, "total_s": total}
    tag = args.tag or ("" if names == list(METRICS) else "_" + "-".join(names))
    out_json = args.out / f"metrics_{args.preset}{tag}.json"
    out_json.write_text(json.dumps(doc, indent=1, default=float))
    print_report(doc, scored)
    print(f"\nwrote {out_json}")
    return 0 if report["all_ok"] else 1


def _fmt(name: str, row: dict) -> str:
    v = row["values"][name]
    return f"{name}={v:.4f}" if v is not None else f"{name}=n/a"


def summarise(rows: list[dict], metrics: dict, series: list[str]) -> dict:
    from scipy.stats import spearmanr

    out: dict = {"units": {}, "all_ok": True}
    for uid in dict.fromkeys(r["unit"] for r in rows):
        urows = [r for r in rows if r["unit"] == uid]
        gt = next(r for r in urows if r["pose_set"] == "ground_truth")
        u: dict = {"series": {}, "spearman": {}}
        for s in series:
            srows = [r for r in urows if r["series"] == s]
            per_metric = {}
            for name, pm in metrics.items():
                sign = -1.0 if pm.higher_is_better else 1.0  # "worse" = larger sign * value
                means = [gt["values"][name]] + [float(np.mean([r["values"][name] for r in srows if r["level"] == lv]))
                                                for lv in LEVELS]
                gt_best = all(sign * r["values"][name] > sign * gt["values"][name] for r in srows)
                monotonic = all(sign * b > sign * a for a, b in zip(means, means[1:]))
                per_metric[name] = {"means": means, "gt_best": gt_best, "monotonic": monotonic}
                out["all_ok"] &= bool(gt_best and monotonic) if s == "extrinsic" else True
            u["series"][s] = per_metric
        for group in [*series, "pooled"]:
            grows = [r for r in urows if r["pose_set"] == "ground_truth" or group in ("pooled", r["series"])]
            err = [r["true_error"]["combined"] for r in grows]
            u["spearman"][group] = {name: float(spearmanr(err, [r["values"][name] for r in grows]).statistic)
                                    for name in metrics}
        u["seconds"] = {name: float(np.median([r["seconds"][name] for r in urows[1:]])) for name in metrics}
        stages = {}
        if "reprojection" in metrics:
            stages["triangulation"] = float(np.median([r["details"]["reprojection"]["triangulation_s"] for r in urows]))
        if "p2m" in metrics:
            stages["mesh"] = float(np.median([r["details"]["p2m"].get("mesh_s", 0.0) for r in urows]))
            stages["lidar_distances"] = float(np.median([r["details"]["p2m"].get("distance_s", 0.0) for r in urows]))
        nvs = next((n for n in NVS_METRICS if n in metrics), None)
        if nvs is not None:  # the first NVS metric of a pose set pays for the shared fit + rendering
            for k in ("load_s", "fit_s", "render_s"):
                stages[f"nvs_{k[:-2]}"] = float(np.median([r["details"][nvs].get(k, 0.0) for r in urows]))
            stages["nvs_train_psnr_db"] = float(np.median([r["details"][nvs].get("train_psnr_db") or 0.0
                                                           for r in urows]))
        u["stage_seconds"] = stages
        out["units"][uid] = u
    return out


def print_report(doc: dict, metrics: dict) -> None:
    s = doc["summary"]
    print(f"\npreset {doc['preset']}, {doc['seeds']} draw(s) per level; features: {doc['features']}")
    for uid, u in s["units"].items():
        print(f"\n## {uid}")
        for series, per_metric in u["series"].items():
            angle, dist = doc["series"][series]
            levels = ["0"] + [f"{lv:g}x" for lv in doc["levels"]]
            print(f"\n{series} (level 1 = {angle:g} deg, {100 * dist:g} cm)")
            print("| metric | " + " | ".join(levels) + " | GT best | monotonic |")
            print("|---|" + "---|" * (len(levels) + 2))
            for name, m in per_metric.items():
                arrow = "↑" if metrics[name].higher_is_better else "↓"
                print(f"| {name} {arrow} | " + " | ".join(f"{v:.4f}" for v in m["means"])
                      + f" | {'yes' if m['gt_best'] else 'NO'} | {'yes' if m['monotonic'] else 'NO'} |")
        print("\nSpearman with the true pose error (ground truth + the series' pose sets; expected sign: + for ↓, "
              "- for ↑):")
        for group, values in u["spearman"].items():
            print(f"  {group}: " + ", ".join(f"{n} {v:+.3f}" for n, v in values.items()))
        print("median seconds per pose set: " + ", ".join(f"{n} {v:.2f}" for n, v in u["seconds"].items())
              + "; stages: " + ", ".join(f"{n} {v:.2f}" for n, v in u["stage_seconds"].items()))
    print(f"\nall extrinsic checks pass: {s['all_ok']}; total {doc['total_s']:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
