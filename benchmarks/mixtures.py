"""How often the selection picks the truly best pose set, over many random mixtures of candidates.

```
.venv/bin/python benchmarks/mixtures.py                                   # default + tiny, seeds 0-2
.venv/bin/python benchmarks/mixtures.py --presets tiny --seeds 0 --mixtures 2 --out benchmarks/work/mix.json
```
Per synthetic scene (`--presets` x `--seeds`, the scenes of `accuracy.py`: extrinsics off by 2 deg / 20 cm in
`original`):
1. A pool of candidates: `--pool` pose sets drawn from `ground_truth`, each with its own random mixture of errors:
   camera extrinsics off (probability 0.8; 0.05-0.6 deg and 0.5-6 cm, per camera in its own direction), per-frame
   jitter of the rig (0.5; 0.01-0.1 deg, 0.3-3 cm), a smooth drift of the trajectory (0.5; 0.02-0.3 deg, 1-8 cm),
   at least one of them, and with `--time-probability` (default 0: none) time offsets of the cameras (each uniform
   in +- a bound of 1-10 ms, which at the scenes' 6-7 m/s moves a camera by up to 7 cm along the track); and the
   optimizer outputs: every `bench-<method>-*` pose set the scene holds (from `accuracy.py`), kiss-icp run where
   missing.
2. `--mixtures` benches: each draws `--candidates` pose sets from the pool and runs `drivepose bench` on them and
   `original` (`--metrics`, no plots, no `selected`); one results entry per bench, with every candidate's metric
   values and true errors per subsequence.
3. The summary, over every (bench, subsequence) of all presets and of each preset: for each selection rule of
   `drivepose.bench.vote` (applied to the benches' values with the bench's own function): accuracy (a truly best
   candidate chosen; truly best by the bench's definition, `drivepose.bench.truth.truly_best`: the pixel error,
   the LiDAR error deciding near-ties), mean and worst regret (pixel error of the chosen / of the truly best), the
   accuracy where the two best differ by less than 20 % in pixel error, how often the call is "too close", the
   accuracy of the clear calls, and the accuracy under each truly-best definition; for each metric: Spearman rho
   with each true-error column, pooled and mean within a subsequence, and how often its best value is the truly
   best.
Resumable: a bench stored in `--out` is not rerun (`--rerun` reruns); metric results are cached in the scenes.
"""
from __future__ import annotations

import argparse
import sys
import zlib
from pathlib import Path
from typing import Any

from _common import RESULTS, WORK, Results, derived_pose_set, drivepose, synthetic_scene

METRICS = "reprojection,track-length,p2m,prec"
SCENE_OPTIONS = {"extrinsic_rotation_deg": 2.0, "extrinsic_translation_m": 0.2}  # accuracy.py's 2 deg / 20 cm
OPTIMIZERS = ("kiss-icp",)  # run on a scene that has no output of theirs (the NeRF ones come from accuracy.py)
CLOSE_GAP = 0.2  # "close" rows: the two best candidates' pixel errors differ by less than this (relative)
# (probability, (deg low, deg high), (m low, m high)) of each error component of a drawn candidate
COMPONENTS = {"extrinsic": (0.8, (0.05, 0.6), (0.005, 0.06)),
              "jitter": (0.5, (0.01, 0.1), (0.003, 0.03)),
              "drift": (0.5, (0.02, 0.3), (0.01, 0.08))}
# (ms low, ms high) of the time component (probability `--time-probability`): the cameras' time offsets, each uniform
# in +- a bound drawn from this range, from its own random stream (the other components' draws do not depend on it)
TIME_OFFSET_BOUND_MS = (1.0, 10.0)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", choices=["default", "tiny"], default=["default", "tiny"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--pool", type=int, default=10, help="drawn candidates per scene")
    ap.add_argument("--mixtures", type=int, default=6, help="benches per scene")
    ap.add_argument("--candidates", type=int, default=5, help="pose sets per bench besides original")
    ap.add_argument("--time-probability", type=float, default=0.0,
                    help="probability that a drawn candidate's cameras get time offsets (0: none)")
    ap.add_argument("--metrics", default=METRICS)
    ap.add_argument("--set", dest="metric_overrides", action="append", default=[], metavar="METRIC.KEY=VALUE")
    ap.add_argument("--out", type=Path, default=RESULTS / "mixtures.json")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--rerun", action="store_true")
    return ap.parse_args(argv)


# --- the candidate pool -------------------------------------------------------------------------------------------
def draw_errors(rng: Any) -> dict[str, tuple[float, float]]:
    """A random mixture of error components: {component: (deg, m)}, at least one component."""
    while True:
        out = {name: (float(rng.uniform(*deg)), float(rng.uniform(*m)))
               for name, (p, deg, m) in COMPONENTS.items() if rng.uniform() < p}
        if out:
            return out


def draw_time_offsets(rng: Any, cameras: list[str], probability: float) -> dict[str, int]:
    """The time component: {camera: offset ns}, or {} (probability 1 - `probability`)."""
    if rng.uniform() >= probability:
        return {}
    bound_ms = rng.uniform(*TIME_OFFSET_BOUND_MS)
    return {cam: int(round(rng.uniform(-bound_ms, bound_ms) * 1e6)) for cam in cameras}


def drawn_pool(scene_path: Path, preset: str, seed: int, size: int,
               time_probability: float = 0.0) -> dict[str, dict[str, Any]]:
    """Write the drawn candidates into the scene (again where one there differs from its draw); {name: the errors
    drawn}."""
    import numpy as np

    from drivepose import open_scene

    scene = open_scene(scene_path)
    truth = scene.pose_set("ground_truth")
    pool = {}
    for i in range(size):
        rng = np.random.default_rng([seed, i, zlib.crc32(preset.encode())])
        errors = draw_errors(rng)
        draw = int(rng.integers(1 << 30))
        offsets = draw_time_offsets(np.random.default_rng([seed, i, zlib.crc32(preset.encode()), 3]), scene.cameras(),
                                    time_probability)
        name = f"mix-{i:02d}"
        stored = scene.pose_set(name) if name in scene.pose_sets() else None
        if stored is None or {k: v for k, v in stored.time_offsets_ns.items() if v} != offsets:
            ps = derived_pose_set(truth, name, draw, scene.cameras() if "extrinsic" in errors else (),
                                  extrinsic=errors.get("extrinsic"), jitter=errors.get("jitter"),
                                  drift=errors.get("drift"))
            ps.time_offsets_ns = dict(offsets)
            scene.write_pose_set(ps, overwrite=stored is not None)
        pool[name] = {k: {"deg": round(v[0], 4), "m": round(v[1], 4)} for k, v in errors.items()}
        if offsets:
            pool[name]["time"] = {"ms": {c: round(v * 1e-6, 2) for c, v in offsets.items()}}
    return pool


def optimizer_pool(scene_path: Path) -> dict[str, dict[str, Any]]:
    """The optimizer outputs of the scene ({name: {"method": m}}), running the missing ones of `OPTIMIZERS`."""
    from accuracy import optimize

    from drivepose import open_scene

    def outputs() -> dict[str, str]:
        scene = open_scene(scene_path)
        found: dict[str, str] = {}
        for name in sorted(scene.pose_sets()):
            method = (scene.pose_set(name).metadata or {}).get("method")
            if name.startswith("bench-") and method and method not in found.values():
                found[name] = method
        return found

    found = outputs()
    for method in OPTIMIZERS:
        if method not in found.values():
            optimize(scene_path, {"benchmark": "mixtures", "method": method, "init": "original", "seed": 0,
                                  "overrides": []}, rerun=False)
    return {name: {"method": method} for name, method in outputs().items()}


# --- one bench ----------------------------------------------------------------------------------------------------
def bench(scene_path: Path, candidates: list[str], args: argparse.Namespace, out: Path) -> dict[str, Any]:
    cmd = ["bench", str(scene_path), "--poses", ",".join(["original", *candidates]), "--metrics", args.metrics,
           "--no-plots", "--no-select", "--out", str(out)]
    cmd += [a for o in args.metric_overrides for a in ("--set", o)]
    doc = drivepose(cmd).doc
    data = doc["datasets"][0]
    proxy = {m: {k: info[k] for k in ("unit", "higher_is_better", "family")} for m, info in doc["metrics"].items()
             if info.get("kind") == "proxy" and not info.get("unavailable")}
    truth_columns = ("true_pixel_px", "true_lidar_m", "true_error")
    rows = {}
    for row in data["rows"]:
        rows[row["subsequence"]] = {
            "values": {c: {m: row["values"].get(m, {}).get(c) for m in proxy} for c in data["columns"]},
            "truth": {c: {t: row["values"].get(t, {}).get(c) for t in truth_columns} for c in data["columns"]}}
    for v in data["vote"]:
        rows[v["subsequence"]]["bench"] = {"winner": v["winner"], "too_close": v["too_close"],
                                           "truly_best": v.get("truly_best")}
    return {"metrics": proxy, "candidates": data["columns"], "rows": rows, "wall_s": doc["stats"]["wall_time_s"]}


# --- the summary --------------------------------------------------------------------------------------------------
def evaluate(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """Every selection rule and every metric against the truly best, over the benches' (bench, subsequence) rows."""
    from drivepose.bench.leaderboard import MetricInfo
    from drivepose.bench.truth import TRULY_BEST_DEFINITIONS, spearman, truly_best
    from drivepose.bench.vote import SELECT_RULES, select_winner

    rules: dict[str, dict[str, Any]] = {r: {"hits": 0, "rows": 0, "regret": [], "close_hits": 0, "close_rows": 0,
                                            "too_close": 0, "clear_hits": 0, "clear_rows": 0,
                                            "by_definition": {d: 0 for d in TRULY_BEST_DEFINITIONS}}
                                        for r in SELECT_RULES}
    metric_best: dict[str, list[int]] = {}
    pooled: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    within: dict[str, dict[str, list[float]]] = {}
    for e in entries:
        n = e["numbers"]
        infos = {m: MetricInfo(m, i["unit"], i["higher_is_better"], i["family"], "proxy")
                 for m, i in n["metrics"].items()}
        for row in n["rows"].values():
            candidates = [c for c in n["candidates"] if c != "ground_truth"]
            errors = {c: row["truth"][c] for c in candidates}
            best = truly_best(errors)
            if not best:
                continue
            pixels = sorted(errors[c]["true_pixel_px"] for c in candidates)
            close = len(pixels) > 1 and pixels[1] < (1 + CLOSE_GAP) * pixels[0]
            best_by = {d: truly_best(errors, d) for d in TRULY_BEST_DEFINITIONS}
            for rule, acc in rules.items():
                v = select_winner(row["values"], infos, candidates, rule)
                hit = v.winner in best
                acc["rows"] += 1
                acc["hits"] += hit
                acc["regret"].append(errors[v.winner]["true_pixel_px"] / pixels[0] if pixels[0] > 0 else 1.0)
                acc["close_rows"] += close
                acc["close_hits"] += close and hit
                acc["too_close"] += bool(v.too_close)
                acc["clear_rows"] += not v.too_close
                acc["clear_hits"] += (not v.too_close) and hit
                for d, b in best_by.items():
                    acc["by_definition"][d] += v.winner in b
            for m, info in infos.items():
                column = {c: row["values"][c].get(m) for c in candidates}
                known = {c: x for c, x in column.items() if x is not None}
                if known:
                    top = (max if info.higher_is_better else min)(known.values())
                    metric_best.setdefault(m, []).append(any(known[c] == top for c in best))
                for t in ("true_pixel_px", "true_lidar_m", "true_error"):
                    xs = [known[c] for c in known if errors[c][t] is not None]
                    ys = [errors[c][t] for c in known if errors[c][t] is not None]
                    px, py = pooled.setdefault(m, {}).setdefault(t, ([], []))
                    px += xs
                    py += ys
                    rho = spearman(xs, ys)["rho"]
                    if rho is not None:
                        within.setdefault(m, {}).setdefault(t, []).append(rho)
    out_rules = {}
    for rule, acc in rules.items():
        rows = acc["rows"]
        out_rules[rule] = {
            "rows": rows, "accuracy": acc["hits"] / rows if rows else None,
            "regret_mean": sum(acc["regret"]) / rows if rows else None,
            "regret_max": max(acc["regret"]) if rows else None,
            "close_rows": acc["close_rows"],
            "close_accuracy": acc["close_hits"] / acc["close_rows"] if acc["close_rows"] else None,
            "too_close_rate": acc["too_close"] / rows if rows else None,
            "clear_accuracy": acc["clear_hits"] / acc["clear_rows"] if acc["clear_rows"] else None,
            "accuracy_by_definition": {d: h / rows if rows else None for d, h in acc["by_definition"].items()}}
    out_metrics = {}
    for m, per in pooled.items():
        out_metrics[m] = {"best_is_truly_best": sum(metric_best.get(m, [])) / len(metric_best[m])
                          if metric_best.get(m) else None,
                          "spearman_pooled": {t: spearman(*xy)["rho"] for t, xy in per.items()},
                          "spearman_within_mean": {t: sum(r) / len(r) for t, r in within.get(m, {}).items() if r}}
    return {"rows": out_rules[next(iter(out_rules))]["rows"], "benches": len(entries), "rules": out_rules,
            "metrics": out_metrics, "close_gap": CLOSE_GAP}


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    args = parse_args(argv)
    results = Results(args.out, "mixtures")
    benches = []
    for preset in args.presets:
        for seed in args.seeds:
            scene_path = synthetic_scene(args.work, preset, seed, SCENE_OPTIONS)
            pool = {**drawn_pool(scene_path, preset, seed, args.pool, args.time_probability),
                    **optimizer_pool(scene_path)}
            names = sorted(pool)
            for k in range(args.mixtures):
                rng = np.random.default_rng([seed, k, zlib.crc32(preset.encode()), 7])
                picked = sorted(rng.choice(names, size=min(args.candidates, len(names)), replace=False).tolist())
                config = {"preset": preset, "seed": seed, "mixture": k, "metrics": args.metrics,
                          "metric_overrides": args.metric_overrides, "candidates": picked,
                          **({"time_probability": args.time_probability} if args.time_probability else {})}
                out = args.work / "bench" / "mixtures" / f"{scene_path.name}-m{k}"
                entry = results.measured(config, lambda: {**bench(scene_path, picked, args, out),
                                                          "pool": {c: pool[c] for c in picked}}, args.rerun)
                if entry["numbers"].get("status") == "failed":
                    print(f"{preset} seed {seed} mixture {k}: failed: {entry['numbers']['failure']}", file=sys.stderr)
                    continue
                benches.append(entry)
                print(f"{preset} seed {seed} mixture {k}: " + ", ".join(
                    f"{s}: {r['bench']['winner']} (truly best {r['bench']['truly_best']})"
                    for s, r in entry["numbers"]["rows"].items()), file=sys.stderr)
    summary = {"all": evaluate(benches),
               "presets": {p: evaluate([b for b in benches if b["config"]["preset"] == p]) for p in args.presets}}
    results.put({"summary": True, "presets": args.presets, "seeds": args.seeds, "metrics": args.metrics,
                 "metric_overrides": args.metric_overrides, "mixtures": args.mixtures,
                 "candidates": args.candidates, "pool": args.pool,
                 **({"time_probability": args.time_probability} if args.time_probability else {})}, summary)
    for name, part in [("all", summary["all"]), *summary["presets"].items()]:
        print(f"== {name}")
        print_summary(part)
    return 0


def print_summary(s: dict[str, Any]) -> None:
    def f(x: float | None, digits: int = 2) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    print(f"{s['benches']} benches, {s['rows']} (bench, subsequence) rows")
    for rule, r in s["rules"].items():
        print(f"{rule:9s} accuracy {f(r['accuracy'])}  regret mean {f(r['regret_mean'], 3)} max {f(r['regret_max'])}"
              f"  close rows {r['close_rows']} accuracy {f(r['close_accuracy'])}  too close {f(r['too_close_rate'])}"
              f"  clear calls accuracy {f(r['clear_accuracy'])}")
    for m, r in s["metrics"].items():
        rho = r["spearman_pooled"]
        print(f"{m:13s} best = truly best {f(r['best_is_truly_best'])}  rho pixel {f(rho.get('true_pixel_px'))}"
              f"  lidar {f(rho.get('true_lidar_m'))}  true_error {f(rho.get('true_error'))}")


if __name__ == "__main__":
    raise SystemExit(main())
