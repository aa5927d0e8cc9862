"""The ground-truth-free metrics against known pose errors, and the majority vote against the truly best pose set.

```
.venv/bin/python benchmarks/selection.py                          # default preset, both questions, 2 draws
.venv/bin/python benchmarks/selection.py --questions vote --metrics reprojection,track-length,p2m,prec,psnr,ssim
.venv/bin/python benchmarks/selection.py --preset tiny --draws 1 --out benchmarks/work/selection-tiny.json
```
Both questions run `drivepose bench` (`--json`, its leaderboard document) on the synthetic scene of `--preset`
(seed 0, converted once under `--work`), with the reference shown, and read its values and true errors
(`drivepose.bench.truth`: mean over the subsequence's sensor frames of translation error + 0.1 m/deg x rotation
error, from `drivepose.compare`):
- `sensitivity`: pose sets derived from `ground_truth`, per series and level, `--draws` random directions each:
  `extrinsic` (every camera extrinsic off by exactly level x (1 deg, 10 cm)) and `trajectory` (every rig pose off
  by exactly level x (0.2 deg, 5 cm), independently per pose), levels 0.5, 1, 2. Per subsequence, series and
  metric: the value at each level (mean over the draws), whether every draw is worse than ground truth, whether
  the means are monotonic in the level, and the Spearman correlation with the true error; over everything, the
  bench's pooled correlation.
- `vote`: the bench's vote over `original`, `kiss-icp` (run by the bench with its defaults) and one draw of each
  series at level 1: which pose set it selects per subsequence, whether that is the truly best (lowest true error),
  and how often each metric alone picks it.
`--set METRIC.KEY=VALUE` passes a metric option to the bench. Each question's configuration is one entry of `--out`;
a rerun replaces it (the bench reuses every stored metric result, so a rerun costs only what changed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from _common import RESULTS, WORK, Results, derived_pose_set, drivepose, optimizer_overrides, synthetic_scene

METRICS = "reprojection,track-length,p2m,prec"
LEVELS = (0.5, 1.0, 2.0)
SERIES = {"extrinsic": (1.0, 0.10), "trajectory": (0.2, 0.05)}  # (deg, m) at level 1
SEED = 0
VOTE_OPTIMIZER = "kiss-icp"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--questions", nargs="+", choices=["sensitivity", "vote"], default=["sensitivity", "vote"])
    ap.add_argument("--preset", choices=["default", "tiny"], default="default")
    ap.add_argument("--draws", type=int, default=2, help="random directions per series and level")
    ap.add_argument("--series", nargs="+", choices=list(SERIES), default=list(SERIES))
    ap.add_argument("--metrics", default=METRICS, help="comma-separated metric names")
    ap.add_argument("--set", dest="metric_overrides", action="append", default=[], metavar="METRIC.KEY=VALUE")
    ap.add_argument("--executor", choices=["process", "sequential"], default="process")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=RESULTS / "selection.json")
    ap.add_argument("--work", type=Path, default=WORK)
    return ap.parse_args(argv)


def pose_set_name(series: str, level: float, draw: int) -> str:
    return f"{series}-{level:g}x-d{draw}"


def write_series(scene_path: Path, series: list[str], draws: int) -> list[str]:
    """Write the derived pose sets into the scene (unchanged ones are left as they are); their names."""
    from drivepose import open_scene

    scene = open_scene(scene_path)
    truth = scene.pose_set("ground_truth")
    names = []
    for s in series:
        angle, distance = SERIES[s]
        for level in LEVELS:
            for draw in range(draws):
                name = pose_set_name(s, level, draw)
                magnitude = (angle * level, distance * level)
                if s == "extrinsic":
                    ps = derived_pose_set(truth, name, draw, scene.cameras(), extrinsic=magnitude)
                else:
                    ps = derived_pose_set(truth, name, draw, jitter=magnitude)
                if name not in scene.pose_sets():
                    scene.write_pose_set(ps)
                names.append(name)
    return names


def bench(scene_path: Path, poses: list[str], args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """`drivepose bench` on one scene, reference shown, no plots, no `selected`; its leaderboard document."""
    cmd = ["bench", str(scene_path), "--poses", ",".join(poses), "--metrics", args.metrics, "--include-reference",
           "--no-plots", "--no-select", "--out", str(out), "--executor", args.executor]
    cmd += ["--workers", str(args.workers)] if args.workers else []
    cmd += [a for o in args.metric_overrides for a in ("--set", o)]
    kiss = optimizer_overrides("default", VOTE_OPTIMIZER)
    cmd += [a for o in kiss for a in ("--optimizer-set", f"{VOTE_OPTIMIZER}.{o}")]
    return drivepose(cmd).doc


def proxy_metrics(doc: dict[str, Any]) -> dict[str, bool]:
    """Ground-truth-free metrics that ran: name -> higher_is_better."""
    return {m: info["higher_is_better"] for m, info in doc["metrics"].items()
            if info.get("kind") == "proxy" and not info.get("unavailable")}


def series_summary(row: dict[str, Any], series: str, draws: int, metric: str, higher: bool) -> dict[str, Any]:
    """One metric along one series on one subsequence: means per level, checks, Spearman with the true error."""
    from drivepose.bench.truth import TRUE_ERROR, spearman

    values, truth = row["values"][metric], row["values"][TRUE_ERROR]
    sign = -1.0 if higher else 1.0  # worse = larger sign * value
    reference = values["ground_truth"]
    names = {lv: [pose_set_name(series, lv, d) for d in range(draws)] for lv in LEVELS}
    if reference is None or any(values.get(n) is None for ns in names.values() for n in ns):
        return {"values": None}
    means = [reference] + [sum(values[n] for n in ns) / len(ns) for ns in names.values()]
    every = [n for ns in names.values() for n in ns]
    pool = ["ground_truth", *every]
    return {"values": means,
            "ground_truth_best": all(sign * values[n] > sign * reference for n in every),
            "monotonic": all(sign * b > sign * a for a, b in zip(means, means[1:])),
            "spearman": spearman([values[p] for p in pool], [truth[p] for p in pool])["rho"]}


def sensitivity(doc: dict[str, Any], series: list[str], draws: int) -> dict[str, Any]:
    data = doc["datasets"][0]
    metrics = proxy_metrics(doc)
    units = {row["subsequence"]: {s: {m: series_summary(row, s, draws, m, higher) for m, higher in metrics.items()}
                                  for s in series} for row in data["rows"]}
    correlation = (data.get("ground_truth") or {}).get("correlation") or {}
    return {"levels": [0.0, *LEVELS], "series_at_level_1": {s: SERIES[s] for s in series}, "units": units,
            "pooled_spearman": {m: c.get("rho") for m, c in correlation.items()},
            "bench_wall_s": doc["stats"]["wall_time_s"]}


def vote(doc: dict[str, Any]) -> dict[str, Any]:
    from drivepose.bench.truth import TRUE_ERROR

    data = doc["datasets"][0]
    truth = data.get("ground_truth") or {}
    mean_true = data["mean"]["values"].get(TRUE_ERROR, {})
    return {"candidates": data["ranked"],
            "subsequences": {v["subsequence"]: {"winner": v["winner"], "truly_best": v.get("truly_best"),
                                                "decided_by": v["decided_by"], "metric_winners": v["metric_winners"]}
                             for v in data["vote"]},
            "vote_accuracy": truth.get("vote_accuracy"), "metric_accuracy": truth.get("metric_accuracy"),
            "mean_values": {m: {p: data["mean"]["values"].get(m, {}).get(p) for p in data["ranked"]}
                            for m in proxy_metrics(doc)},
            "true_error_m": {p: mean_true.get(p) for p in data["ranked"]},
            "spearman": {m: c.get("rho") for m, c in (truth.get("correlation") or {}).items()},
            "bench_wall_s": doc["stats"]["wall_time_s"]}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "selection")
    scene_path = synthetic_scene(args.work, args.preset, SEED)
    metrics = [m for m in args.metrics.split(",") if m]
    base = {"preset": args.preset, "seed": SEED, "metrics": metrics, "metric_overrides": args.metric_overrides}
    if "sensitivity" in args.questions:
        names = write_series(scene_path, args.series, args.draws)
        doc = bench(scene_path, ["original", *names], args, args.work / "bench" / f"{args.preset}-sensitivity")
        config = {"question": "sensitivity", **base, "series": args.series, "draws": args.draws}
        numbers = sensitivity(doc, args.series, args.draws)
        results.put(config, numbers)
        print_sensitivity(numbers)
    if "vote" in args.questions:
        candidates = [pose_set_name(s, 1.0, 0) for s in args.series]
        write_series(scene_path, args.series, 1)
        doc = bench(scene_path, ["original", VOTE_OPTIMIZER, *candidates], args,
                    args.work / "bench" / f"{args.preset}-vote")
        numbers = vote(doc)
        results.put({"question": "vote", **base, "candidates": numbers["candidates"]}, numbers)
        print_vote(numbers)
    print(f"\nresults: {args.out}")
    return 0


def print_sensitivity(numbers: dict[str, Any]) -> None:
    levels = " | ".join(f"{lv:g}x" for lv in numbers["levels"])
    for unit, per_series in numbers["units"].items():
        for series, per_metric in per_series.items():
            print(f"\n{unit}, {series}\n| metric | {levels} | GT best | monotonic | Spearman |\n|---|" + "---|" * 7)
            for metric, m in per_metric.items():
                if m["values"] is None:
                    print(f"| {metric} | n/a |")
                    continue
                print(f"| {metric} | " + " | ".join(f"{v:.4g}" for v in m["values"])
                      + f" | {'yes' if m['ground_truth_best'] else 'NO'} | {'yes' if m['monotonic'] else 'NO'} | "
                      f"{m['spearman'] if m['spearman'] is None else round(m['spearman'], 2)} |")


def print_vote(numbers: dict[str, Any]) -> None:
    for sub, v in numbers["subsequences"].items():
        print(f"{sub}: the vote selects {v['winner']} ({v['decided_by']}); truly best {v['truly_best']}")
    acc = numbers["vote_accuracy"] or {}
    print(f"vote accuracy {acc.get('hits')}/{acc.get('total')}; per metric: "
          + ", ".join(f"{m} {a['hits']}/{a['total']}" for m, a in (numbers["metric_accuracy"] or {}).items()))


if __name__ == "__main__":
    sys.exit(main())
