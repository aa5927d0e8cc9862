"""The four optimizers side by side, from the result files the accuracy benchmarks wrote (no new runs).

```
.venv/bin/python benchmarks/optimizers_table.py benchmarks/results/optimizers_default_*.json \
    benchmarks/results/moisst_default_photometric_seed?.json
```
Reads both layouts: `optimizers_accuracy.py` (one record per method, level and seed) and `moisst_accuracy.py` (one
record per seed, method `moisst`, level taken from the starting error). A (method, level, seed) found in several files
keeps the last file's record. A run without the photometric stage 0 is shown as "moisst (field only)" / "soac (field
only)" (the papers' schedules), one whose schedule differs otherwise from the method's current default with the
differing settings (`label`). Prints one markdown row per run, then per (method, level) the mean over the seeds of
the median extrinsic errors, the worst camera, the whole-trajectory ATE (rigid alignment) and the wall time.
"""
from __future__ import annotations

import argparse
import functools
import json
from collections import defaultdict
from pathlib import Path


# The settings that make an optimizer's schedule and budget; a run whose values differ from its method's current
# defaults is labelled with them, so rows of earlier defaults never pass for the current one.
SCHEDULE_KEYS = ("photometric_init", "photometric_refine", "pose_warmup", "photometric_refine_trajectory_lr",
                 "acceptance_check", "iterations", "calibration_iterations", "camera_rays", "proposal_samples",
                 "camera_samples")


@functools.lru_cache(maxsize=None)  # one Config per method, not per row
def default_schedule(method: str) -> dict:
    from drivepose.plugins import load_plugin

    try:
        config = load_plugin("optimizer", method).Config()
    except Exception:  # noqa: BLE001  (an optimizer that is not installed here: no label beyond its name)
        return {}
    return {k: getattr(config, k) for k in SCHEDULE_KEYS if hasattr(config, k)}


def label(method: str, config: dict | None, overrides: list[str] = ()) -> str:
    """The method's name, marked where its schedule is not its current default one: "(field only)" without the
    photometric stage 0 (the papers' schedules), else the differing settings. A setting missing from a recorded
    config did not exist yet, i.e. was off; a record without its config (the oldest files) is judged by its
    overrides alone."""
    from drivepose.config import parse_override

    default = default_schedule(method)
    if config is None:
        config = {}
        for o in overrides:  # "method:key=value" or "key=value", parsed as `--set` parses them
            (key, *_), raw = parse_override(o.split(":", 1)[-1])
            if key in default:
                config[key] = raw.parsed
        default = {k: v for k, v in default.items() if k in config}

    def value(k, v):
        return config.get(k, False if isinstance(v, bool) else 0.0)

    if "photometric_init" in default and not value("photometric_init", True):
        return f"{method} (field only)"
    diffs = [f"{k}={value(k, v)}" for k, v in default.items() if k != "photometric_init" and value(k, v) != v]
    return f"{method} ({', '.join(diffs)})" if diffs else method


def rows_of(path: Path) -> list[dict]:
    out = []
    for r in json.loads(path.read_text()):
        if "method" in r:  # optimizers_accuracy.py
            r = {**r, "method": label(r["method"], r.get("config"), r.get("overrides", []))}
            if r.get("status", "ok") != "ok":
                out.append({"method": r["method"], "level": r["level"], "seed": r["seed"], "failed": r.get("error", "")})
                continue
            b, a = r["before"]["summary"], r["after"]["summary"]
            out.append({"method": r["method"], "level": r["level"], "seed": r["seed"],
                        "rot": (b["ext_rot_median"], a["ext_rot_median"], a["ext_rot_max"]),
                        "trans": (b["ext_trans_median"], a["ext_trans_median"], a["ext_trans_max"]),
                        "ate": (r["before"]["ate_cm"], r["after"]["ate_cm"]), "spread": a["spread_rot_max"],
                        "wall": r["wall_s"], "file": path.name})
        else:  # moisst_accuracy.py
            s = r["summary"]
            level = f"{s['median_rot_deg'][0]:g}:{s['median_trans_cm'][0] / 100:g}"
            out.append({"method": label("moisst", r.get("config"), r.get("overrides", [])), "level": level, "seed": r["seed"],
                        "rot": (s["median_rot_deg"][0], s["median_rot_deg"][1], s["max_rot_deg"][1]),
                        "trans": (s["median_trans_cm"][0], s["median_trans_cm"][1], s["max_trans_cm"][1]),
                        "ate": tuple(s["ate_all_cm"]), "spread": 0.0, "wall": r["wall_s"], "file": path.name})
    return out


def mean(xs: list[float]) -> float:
    return sum(xs) / len(xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", type=Path)
    a = ap.parse_args()
    runs: dict[tuple, dict] = {}
    for f in a.files:
        for r in rows_of(f):
            runs[(r["method"], r["level"], r["seed"])] = r
    order = {"moisst": 0, "soac": 1, "nerfacto": 2, "kiss-icp": 3}

    def rank(method: str) -> int:
        return order.get(method.split(" ")[0], 9)

    keys = sorted(runs, key=lambda k: (k[1], rank(k[0]), k[0], k[2]))
    print("| method | level | seed | ext. rot deg median (max) | ext. trans cm median (max) | ATE cm (whole) | "
          "rig spread deg | wall s | file |")
    print("|---|---|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    for k in keys:
        r = runs[k]
        if "failed" in r:
            print(f"| {k[0]} | {k[1]} | {k[2]} | failed: {r['failed'][:80]} | | | | | |")
            continue
        groups[k[:2]].append(r)
        print(f"| {k[0]} | {k[1]} | {k[2]} | {r['rot'][0]:.2f} → {r['rot'][1]:.3f} ({r['rot'][2]:.3f}) | "
              f"{r['trans'][0]:.1f} → {r['trans'][1]:.2f} ({r['trans'][2]:.2f}) | {r['ate'][0]:.2f} → {r['ate'][1]:.2f} | "
              f"{r['spread']:.2f} | {r['wall']:.0f} | {r['file']} |")
    print()
    print("| method | level | seeds | ext. rot deg, mean of medians (worst camera) | ext. trans cm, mean of medians "
          "(worst) | ATE cm, mean | wall s, mean |")
    print("|---|---|---|---|---|---|---|")
    for (method, level), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], rank(kv[0][0]), kv[0][0])):
        print(f"| {method} | {level} | {len(rs)} | {mean([r['rot'][1] for r in rs]):.3f} ({max(r['rot'][2] for r in rs):.3f}) | "
              f"{mean([r['trans'][1] for r in rs]):.2f} ({max(r['trans'][2] for r in rs):.2f}) | "
              f"{mean([r['ate'][0] for r in rs]):.2f} → {mean([r['ate'][1] for r in rs]):.2f} | "
              f"{mean([r['wall'] for r in rs]):.0f} |")


if __name__ == "__main__":
    main()
