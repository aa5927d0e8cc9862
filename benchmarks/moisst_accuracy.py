"""MOISST accuracy against synthetic ground truth: convert + optimize + compare, for a few seeds.

```
.venv/bin/python benchmarks/moisst_accuracy.py --preset default --seeds 0 1 2 --out benchmarks/results/moisst
.venv/bin/python benchmarks/moisst_accuracy.py --preset tiny --seeds 0 --set calibration_iterations=300
.venv/bin/python benchmarks/moisst_accuracy.py --preset default --seeds 0 --init ground_truth   # stability
```
Prints a table (rotation / translation error of every non-reference sensor's extrinsic before -> after, trajectory
ATE after rigid alignment per subsequence before -> after, wall time), writes `<out>/moisst_<preset>[_seedN].json`
and an
error-vs-time plot `<out>/moisst_<preset>_curve.png` (the extrinsic error of every logged iteration, recomputed
from the correction twists in the optimizer's record, against the stage's wall time).
Ground truth is read here only; the optimizer never sees it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from drivepose.compare import align_rigid
from drivepose.geometry import se3

ROOT = Path(__file__).resolve().parents[1]
SMOOTH_FRAMES = 5  # the moving average that separates a drift-like ATE part from frame-to-frame jitter


def ate(est: np.ndarray, ref: np.ndarray) -> float:
    """RMSE (m) of positions after the rigid alignment of est onto ref."""
    A = align_rigid(est, ref)
    d = se3.transform_points(A, est) - ref
    return float(np.sqrt((d ** 2).sum(1).mean()))


def decompose(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """RMS (cm) of the residual after the rigid alignment of `estimate` onto `reference` (N, 3), whole and per
    direction (along the reference track, lateral, vertical) x time scale (smooth = a `SMOOTH_FRAMES` moving
    average, rough = the rest)."""
    e = se3.transform_points(align_rigid(estimate, reference), estimate) - reference
    k = SMOOTH_FRAMES
    padded = np.pad(e, ((k // 2, k // 2), (0, 0)), mode="edge")
    smooth = np.stack([np.convolve(padded[:, i], np.ones(k) / k, mode="valid") for i in range(3)], axis=1)
    along = np.gradient(reference, axis=0)
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    lateral = np.cross([0.0, 0.0, 1.0], along)
    lateral /= np.linalg.norm(lateral, axis=1, keepdims=True)
    vertical = np.tile([0.0, 0.0, 1.0], (len(e), 1))

    def rms(x):
        return round(100 * float(np.sqrt(np.mean(x ** 2))), 2)

    out = {"ate_cm": round(100 * float(np.sqrt((e ** 2).sum(1).mean())), 2)}
    for part, x in (("smooth", smooth), ("rough", e - smooth)):
        for name, axis in (("along", along), ("lateral", lateral), ("vertical", vertical)):
            out[f"{part}_{name}_cm"] = rms((x * axis).sum(1))
    return out


def compare(scene, estimate, reference) -> dict:
    out = {"extrinsics": {}, "ate_m": {}, "ate_parts_cm": {}}
    for s in reference.extrinsics:
        if s == reference.reference_sensor:
            continue
        r, t = se3.relative_error(estimate.extrinsics[s], reference.extrinsics[s])
        out["extrinsics"][s] = {"rot_deg": float(r), "trans_cm": float(100 * t)}
    ts = reference.trajectory.timestamps_ns
    subs = scene.subsequences()
    for sub in subs:
        m = sub.contains(ts)
        est, ref = estimate.T_world_from_rig(ts[m])[:, :3, 3], reference.trajectory.positions[m]
        out["ate_m"][sub.id] = ate(est, ref)
        if len(ref) >= SMOOTH_FRAMES:  # where the trajectory error is (along-track, lateral, vertical)
            out["ate_parts_cm"][sub.id] = decompose(est, ref)
    out["ate_m"]["all"] = ate(estimate.T_world_from_rig(ts)[:, :3, 3], reference.trajectory.positions)
    try:  # the project's own comparison (whole trajectory, pose-based alignment), when available
        from drivepose.compare import compare_pose_sets

        tr = compare_pose_sets(estimate, reference)["trajectory"]
        out["compare_ate_aligned_rmse_m"] = float(tr["ate_aligned_rmse_m"])
    except Exception:  # noqa: BLE001 - optional
        pass
    # frame-to-frame consistency: relative pose error between consecutive samples (jitter)
    E = estimate.T_world_from_rig(ts)
    G = reference.trajectory.T_world_from_x
    rel_e = se3.inverse(E[:-1]) @ E[1:]
    rel_g = se3.inverse(G[:-1]) @ G[1:]
    out["rpe_cm"] = float(100 * np.sqrt((se3.relative_error(rel_e, rel_g)[1] ** 2).mean()))
    return out


def _reduction(before_m: float, after_m: float) -> float | None:
    """Relative ATE reduction; None from (numerically) exact poses, where a ratio of two round-offs means nothing."""
    return None if before_m < 1e-6 else 1.0 - after_m / before_m


def summarise(before: dict, after: dict) -> dict:
    rot_b = [v["rot_deg"] for v in before["extrinsics"].values()]
    rot_a = [v["rot_deg"] for v in after["extrinsics"].values()]
    tr_b = [v["trans_cm"] for v in before["extrinsics"].values()]
    tr_a = [v["trans_cm"] for v in after["extrinsics"].values()]
    subs = [k for k in before["ate_m"] if k != "all"]
    ate_b = float(np.mean([before["ate_m"][k] for k in subs])) if subs else before["ate_m"]["all"]
    ate_a = float(np.mean([after["ate_m"][k] for k in subs])) if subs else after["ate_m"]["all"]
    better = all(a["rot_deg"] < b["rot_deg"] and a["trans_cm"] < b["trans_cm"]
                 for a, b in zip(after["extrinsics"].values(), before["extrinsics"].values()))
    return {"median_rot_deg": [float(np.median(rot_b)), float(np.median(rot_a))],
            "median_trans_cm": [float(np.median(tr_b)), float(np.median(tr_a))],
            "max_rot_deg": [float(np.max(rot_b)), float(np.max(rot_a))],
            "max_trans_cm": [float(np.max(tr_b)), float(np.max(tr_a))],
            "ate_cm": [100 * ate_b, 100 * ate_a], "ate_reduction": _reduction(ate_b, ate_a),
            "ate_all_cm": [100 * before["ate_m"]["all"], 100 * after["ate_m"]["all"]],
            "rpe_cm": [before["rpe_cm"], after["rpe_cm"]], "every_sensor_better": better}


def _percent(fraction: float | None) -> str:
    return "n/a" if fraction is None else f"{100 * fraction:.0f}%"


def curve_points(record: dict, scene, init, gt) -> list[tuple[float, float, float]]:
    """(elapsed s, median rot error deg, median trans error cm) of every logged iteration (from its E_cor twists),
    in time order. Stages that ran side by side in worker processes overlap: a stage's start is its
    `finished_unix` less its `wall_s` (older records without it: the stages one after the other)."""
    stages = list(record["stages"].values())
    timed = all("finished_unix" in st for st in stages)
    t0 = min((st["finished_unix"] - st["wall_s"] for st in stages), default=0.0) if timed else 0.0
    pts = []
    offset = 0.0
    for stage in stages:
        start = stage["finished_unix"] - stage["wall_s"] - t0 if timed else offset
        for e in stage.get("log", []):  # the acceptance test logs no iterations
            if "twists" not in e:
                continue
            rots, trans = [], []
            for s, tw in e["twists"].items():
                tw = np.asarray(tw, dtype=np.float64)
                T = init.extrinsics[s] @ se3.from_rotvec_translation(tw[3:], tw[:3])
                r, t = se3.relative_error(T, gt.extrinsics[s])
                rots.append(float(r))
                trans.append(float(100 * t))
            pts.append((start + e["time_s"], float(np.median(rots)), float(np.median(trans))))
        offset += stage["wall_s"]
    return sorted(pts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--scenes", type=Path, default=Path("/tmp/drivepose-bench-scenes"))
    ap.add_argument("--init", default="original", help="pose set to start from (original | ground_truth)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="moisst config key=value")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--label", default="", help="added to the result file's name (e.g. session9)")
    ap.add_argument("--scene-set", dest="scene_overrides", action="append", default=[],
                    help="synthetic adapter option key=value (e.g. width=480 height=320)")
    args = ap.parse_args(argv)

    from drivepose.config import build_config
    from drivepose.format.v1 import open_scene
    from drivepose.progress import NullProgress, RichProgress
    from drivepose_adapters.synthetic import SyntheticAdapter
    from drivepose_optimizers.moisst import MoisstOptimizer

    args.out.mkdir(parents=True, exist_ok=True)
    rows, results = [], []
    progress = RichProgress() if sys.stderr.isatty() else NullProgress()
    scene_options = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.scene_overrides)}
    suffix = "".join(f"-{k}{v}" for k, v in sorted(scene_options.items()))
    for seed in args.seeds:
        path = args.scenes / f"{args.preset}-seed{seed}{suffix}"
        if not (path / "scene.json").exists():
            SyntheticAdapter(SyntheticAdapter.Config(preset=args.preset, seed=seed, **scene_options)).convert(
                None, None, path, NullProgress())
        scene = open_scene(path)
        gt, init = scene.pose_set("ground_truth"), scene.pose_set(args.init)
        config = build_config(MoisstOptimizer.Config, {"seed": seed, "device": args.device}, args.overrides)
        t0 = time.perf_counter()
        result = MoisstOptimizer(config).run(scene, init, scene.subsequences(), None, progress)
        wall = time.perf_counter() - t0
        before, after = compare(scene, init, gt), compare(scene, result.pose_set, gt)
        summary = summarise(before, after)
        curve = curve_points(result.record, scene, init, gt)
        results.append({"seed": seed, "preset": args.preset, "scene_overrides": args.scene_overrides,
                        "init": args.init, "wall_s": wall,
                        "summary": summary, "before": before, "after": after, "curve": curve,
                        "peak_memory_mb": result.record["peak_memory_mb"], "device": result.record["device"],
                        "overrides": args.overrides, "config": result.record["config"],
                        "stage_wall_s": {k: v["wall_s"] for k, v in result.record["stages"].items()}})
        s = summary
        rows.append(f"{seed:>4} | {s['median_rot_deg'][0]:.3f} -> {s['median_rot_deg'][1]:.3f} "
                    f"(max {s['max_rot_deg'][1]:.3f}) | {s['median_trans_cm'][0]:.2f} -> {s['median_trans_cm'][1]:.2f} "
                    f"(max {s['max_trans_cm'][1]:.2f}) | {s['ate_cm'][0]:.2f} -> {s['ate_cm'][1]:.2f} "
                    f"({_percent(s['ate_reduction'])}) | {s['rpe_cm'][0]:.2f} -> {s['rpe_cm'][1]:.2f} | "
                    f"{'yes' if s['every_sensor_better'] else 'NO'} | {wall:.0f}")
        print(rows[-1], flush=True)
    header = ("seed | ext. rot deg (median) | ext. trans cm (median) | ATE cm (per subsequence) | RPE cm | "
              "all better | wall s")
    print(header)
    print("\n".join(rows))
    # every override is in the name, so a variant never overwrites the default run's file
    tag = f"moisst_{args.preset}" + "".join(f"_{kv.replace('=', '')}" for kv in args.scene_overrides) + \
        "".join(f"_{kv.replace('=', '')}" for kv in args.overrides) + \
        ("" if args.init == "original" else f"_{args.init}") + (f"_{args.label}" if args.label else "") + \
        (f"_seed{args.seeds[0]}" if len(args.seeds) == 1 else "")
    (args.out / f"{tag}.json").write_text(json.dumps(results, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        for r in results:
            if r["curve"]:
                c = np.asarray(r["curve"])
                a1.plot(c[:, 0] / 60, c[:, 1], label=f"seed {r['seed']}")
                a2.plot(c[:, 0] / 60, c[:, 2], label=f"seed {r['seed']}")
        a1.set(xlabel="wall time (min)", ylabel="median extrinsic rotation error (deg)", yscale="log")
        a2.set(xlabel="wall time (min)", ylabel="median extrinsic translation error (cm)", yscale="log")
        for a in (a1, a2):
            a.grid(True, which="both", alpha=0.3)
            a.legend()
        fig.suptitle(f"MOISST on synthetic '{args.preset}' (init {args.init})")
        fig.tight_layout()
        fig.savefig(args.out / f"{tag}_curve.png", dpi=100)
    except ImportError:
        print("matplotlib is not installed: no plot", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
