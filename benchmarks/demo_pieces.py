"""Where the time of `drivepose demo` goes: each optimizer and each metric timed alone on the demo scene.

```
nice -n 19 env OMP_NUM_THREADS=1 .venv/bin/python benchmarks/demo_pieces.py --budget full \
    --pieces kiss-icp moisst soac nerfacto reprojection p2m psnr --json benchmarks/results/demo_pieces_full.json
nice -n 19 env OMP_NUM_THREADS=1 .venv/bin/python benchmarks/demo_pieces.py --budget full --pieces moisst \
    --set moisst.calibration_iterations=200 --tag moisst-200
```
Every piece runs in this process, one after the other, with the demo's options for the budget
(`drivepose.cli.demo.demo_overrides` / `metric_overrides`) plus `--set PLUGIN.key=value`, on the demo's synthetic
scene (generated once into `--work`, like `drivepose demo`, or `--scene`). One thread per piece (OMP_NUM_THREADS=1):
the demo's process pool gives each of its 2 workers one thread on the 2-core machine, so a piece's time here is
what it costs one worker.

- optimizer pieces (`moisst`, `soac`, `nerfacto`, `kiss-icp`, any installed optimizer): a fresh run (pose set
  `piece-<name>-<hash>`, run folder removed first), wall time, and the true error of the result against
  `ground_truth` (the demo summary's number: mean over the subsequences of `drivepose.bench.truth.true_errors`)
  next to `original`'s;
- metric pieces (any metric): `--pose-set` (default `original`) on each subsequence (`--subsequences`, default the
  first), forced (no stored result reused); the first geometric metric also pays the scene's SIFT features and
  matches (reported separately as `features_s`), the NVS ones their field fit (`fit_s`, `render_s`).
Results print as a Markdown table and, with `--json`, are written to a file.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path


def demo_scene(work: Path, budget: str) -> Path:
    from drivepose.cli.demo import SCENE_PRESET, SEED
    from drivepose.plugins import create_plugin
    from drivepose.progress import NullProgress

    adapter = create_plugin("adapter", "synthetic", overrides=[f"preset={SCENE_PRESET[budget]}", f"seed={SEED}"])
    path = work / "scenes" / adapter.scenes(None)[0]
    if not (path / "scene.json").is_file():
        t0 = time.perf_counter()
        adapter.convert(None, None, path, NullProgress())
        print(f"generated {path} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return path


def mean_true_error(scene, pose_set: str) -> dict[str, float]:
    from drivepose.bench.truth import true_errors

    subs = scene.subsequences() or [None]
    rows = [true_errors(scene, scene.pose_set(pose_set), scene.pose_set("ground_truth"), s) for s in subs]
    keys = ("true_error", "extrinsic_rotation_deg", "extrinsic_translation_m", "ate_rmse_m")
    return {k: float(sum(r[k] for r in rows) / len(rows)) for k in keys}


def run_optimizer_piece(scene_path: Path, name: str, budget: str, extra: list[str]) -> dict:
    from drivepose import open_scene
    from drivepose.cli.demo import FIELD_BUDGETS, demo_overrides
    from drivepose.optimization import run_optimizer
    from drivepose.plugins import load_plugin

    cls = load_plugin("optimizer", name)
    overrides = demo_overrides(name, cls, budget, FIELD_BUDGETS) + extra
    tag = hashlib.sha256(json.dumps(overrides).encode()).hexdigest()[:8]
    out = f"piece-{name}-{tag}"
    scene = open_scene(scene_path)
    if out in scene.pose_sets():
        shutil.rmtree(scene_path / "pose_sets" / out)
    shutil.rmtree(scene_path / "runs" / out, ignore_errors=True)
    t0 = time.perf_counter()
    summary = run_optimizer(scene_path, name, "original", "all", None, overrides, out)
    wall = time.perf_counter() - t0
    scene = open_scene(scene_path)
    return {"piece": name, "kind": "optimizer", "overrides": overrides, "wall_s": round(wall, 1),
            "optimizer_wall_s": round(float(summary.get("wall_time_s", wall)), 1),
            "true": mean_true_error(scene, out), "original": mean_true_error(scene, "original"), "pose_set": out}


def run_metric_piece(scene_path: Path, name: str, budget: str, extra: list[str], pose_set: str,
                     subsequences: list[str] | None) -> dict:
    from drivepose import open_scene
    from drivepose.cli.demo import metric_overrides
    from drivepose.evaluation.runner import prepare_metrics, run_evaluation

    overrides = [o for o in metric_overrides(budget) if o.startswith(f"{name}.")] + [f"{name}.{o}" for o in extra]
    (pm,) = prepare_metrics([name], None, overrides)
    scene = open_scene(scene_path)
    subs = subsequences or [scene.subsequences()[0].id]
    rows = []
    for sub in subs:
        t0 = time.perf_counter()
        ev = run_evaluation(scene, [pose_set], [pm], [sub], force=True)
        wall = time.perf_counter() - t0
        r = ev.results[0]
        d = r.details or {}
        feats = d.get("features") or {}
        rows.append({"subsequence": sub, "wall_s": round(wall, 1), "value": r.value, "reason": r.reason,
                     "fit_s": d.get("fit_s"), "render_s": d.get("render_s"), "load_s": d.get("load_s"),
                     "fit_cached": d.get("fit_cached"), "features_cached": d.get("features_cached"),
                     "triangulation_s": d.get("triangulation_s"), "images": d.get("images"),
                     "features": feats})
    return {"piece": name, "kind": "metric", "overrides": overrides, "pose_set": pose_set, "rows": rows,
            "wall_s": round(sum(r["wall_s"] for r in rows), 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", choices=["full", "quick", "test"], default="full")
    ap.add_argument("--pieces", nargs="+", required=True, help="optimizer and metric plugin names, in order")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="PLUGIN.key=value")
    ap.add_argument("--scene", type=Path, default=None, help="scene folder (default: the demo scene in --work)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/drivepose-demo-pieces"))
    ap.add_argument("--pose-set", default="original", help="pose set the metric pieces score")
    ap.add_argument("--subsequences", nargs="*", default=None, help="subsequences of the metric pieces")
    ap.add_argument("--tag", default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from drivepose.plugins import plugin_names

    optimizers, metrics = set(plugin_names("optimizer")), set(plugin_names("metric"))
    scene_path = args.scene or demo_scene(args.work, args.budget)
    load = os.getloadavg()
    results = []
    for piece in args.pieces:
        extra = [o.split(".", 1)[1] for o in args.overrides if o.split(".", 1)[0] == piece]
        print(f"[{time.strftime('%H:%M:%S')}] {piece} {' '.join(extra)}", file=sys.stderr, flush=True)
        if piece in optimizers:
            r = run_optimizer_piece(scene_path, piece, args.budget, extra)
        elif piece in metrics:
            r = run_metric_piece(scene_path, piece, args.budget, extra, args.pose_set, args.subsequences)
        else:
            raise SystemExit(f"{piece!r} is neither an optimizer ({sorted(optimizers)}) nor a metric "
                             f"({sorted(metrics)})")
        r["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
        results.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    doc = {"budget": args.budget, "scene": str(scene_path), "tag": args.tag, "date": time.strftime("%Y-%m-%d %H:%M %Z"),
           "threads": os.environ.get("OMP_NUM_THREADS"), "load_average_start": [round(x, 2) for x in load],
           "pieces": results}
    print("| piece | wall s | details |\n|---|---|---|")
    for r in results:
        if r["kind"] == "optimizer":
            t, o = r["true"], r["original"]
            detail = (f"true error {o['true_error']:.3f} -> {t['true_error']:.3f} m, extrinsic rot "
                      f"{o['extrinsic_rotation_deg']:.2f} -> {t['extrinsic_rotation_deg']:.2f} deg")
        else:
            detail = "; ".join(f"{x['subsequence']}: {x['value']} ({x['wall_s']} s"
                               + (f", fit {x['fit_s']} s, render {x['render_s']} s" if x.get("fit_s") else "")
                               + ")" for x in r["rows"])
        print(f"| {r['piece']} {' '.join(o for o in r['overrides'])} | {r['wall_s']} | {detail} |")
    if args.json:
        from drivepose.atomic import write_json

        write_json(args.json, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
