"""How long `drivepose demo --quick` and `drivepose demo` take, and what they find.

```
.venv/bin/python benchmarks/demo_timing.py                        # both budgets, each from a fresh folder
.venv/bin/python benchmarks/demo_timing.py --budgets quick
```
Each budget runs `drivepose demo [--quick] --out <work>/demo-<budget> --json` in a subprocess, from an empty folder
(`--resume` keeps the folder: the demo then reuses its scene, pose sets and metric results, and the time measures
a rerun). Recorded: wall time, CPU time of the whole process tree, peak memory of its largest process, the demo's own
stage times (scene, optimizers with the metric batches beside them, bench), each pose set's mean true error, and the
vote per subsequence against the truly best pose set. Each configuration is one entry of `--out`; a rerun replaces
it.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path
from typing import Any

from _common import RESULTS, WORK, Results, drivepose


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budgets", nargs="+", choices=["quick", "full"], default=["quick", "full"])
    ap.add_argument("--executor", choices=["process", "sequential"], default="process")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--resume", action="store_true", help="keep the demo folder: time a rerun")
    ap.add_argument("--out", type=Path, default=RESULTS / "demo_timing.json")
    ap.add_argument("--work", type=Path, default=WORK)
    return ap.parse_args(argv)


def summary(doc: dict[str, Any]) -> dict[str, Any]:
    from drivepose.bench.truth import TRUE_ERROR

    data = doc["datasets"][0]
    truth = data.get("ground_truth") or {}
    mean = data["mean"]["values"]
    optimizers = doc["demo"]["optimizers"]
    return {"timings_s": doc["demo"]["timings"],
            "optimizer_wall_s": {name: o.get("wall_time_s") for name, o in optimizers.items()},
            "true_error_m": {p: mean.get(TRUE_ERROR, {}).get(p) for p in data["ranked"]},
            "extrinsic_rotation_deg": {p: mean.get("extrinsic_rotation_deg", {}).get(p) for p in data["ranked"]},
            "vote": {v["subsequence"]: {"winner": v["winner"], "truly_best": v.get("truly_best")}
                     for v in data["vote"]},
            "vote_accuracy": truth.get("vote_accuracy"),
            "skipped": [s["optimizer"] for s in doc["demo"]["skipped"]],
            "metric_results": {"computed": doc["stats"]["computed"], "reused": doc["stats"]["cached"]}}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "demo_timing")
    hidden_budget = os.environ.get("DRIVEPOSE_DEMO_BUDGET")  # the test suite's smaller `--quick`
    for budget in args.budgets:
        folder = (args.work / f"demo-{budget}").resolve()
        if folder.exists() and not args.resume:
            shutil.rmtree(folder)
        cmd = ["demo", "--out", str(folder), "--executor", args.executor, *(["--quick"] if budget == "quick" else [])]
        cmd += ["--workers", str(args.workers)] if args.workers else []
        done = drivepose(cmd)
        numbers = {"wall_s": done.wall_s, "cpu_s": done.cpu_s, "peak_rss_mb": done.peak_rss_mb, **summary(done.doc)}
        config = {"budget": budget, "executor": args.executor, "workers": args.workers, "resumed": args.resume}
        if hidden_budget and budget == "quick":
            config["hidden_budget"] = hidden_budget
        results.put(config, numbers)
        acc = numbers["vote_accuracy"] or {}
        print(f"demo {budget}: {done.wall_s:.0f} s wall, {done.cpu_s:.0f} CPU-s; true error "
              + ", ".join(f"{p} {e:.3f} m" for p, e in numbers["true_error_m"].items() if e is not None)
              + f"; vote truly best in {acc.get('hits')}/{acc.get('total')}", flush=True)
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
