"""The four optimizers side by side, from the result files the accuracy benchmarks wrote (no new runs).

```
.venv/bin/python benchmarks/optimizers_table.py benchmarks/results/optimizers_default_*.json \
    benchmarks/results/moisst_default_photometric_seed?.json
```
Reads both layouts: `optimizers_accuracy.py` (one record per method, level and seed) and `moisst_accuracy.py` (one
record per seed, method `moisst`, level taken from the starting error). A (method, level, seed) found in several files
keeps the last file's record. A run whose overrides switch MOISST's photometric stage 0 off is shown as
"moisst (field only)" (the paper's schedule), SOAC with it on as "soac + stage 0". Prints one markdown row per run, then per (method, level) the mean over the seeds of
the median extrinsic errors, the worst camera, the whole-trajectory ATE (rigid alignment) and the wall time.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def label(method: str, overrides: list[str]) -> str:
    """The method's name, marked where its schedule is not its default one (the photometric stage 0 on or off)."""
    flags = {o.split(":", 1)[-1] for o in overrides}
    if "photometric_init=false" in flags:
        return f"{method} (field only)"
    if "photometric_init=true" in flags and method != "moisst":
        return f"{method} + stage 0"
    return method


def rows_of(path: Path) -> list[dict]:
    out = []
    for r in json.loads(path.read_text()):
        if "method" in r:  # optimizers_accuracy.py
            r = {**r, "method": label(r["method"], r.get("overrides", []))}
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
            out.append({"method": label("moisst", r.get("overrides", [])), "level": level, "seed": r["seed"],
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
    order = {"moisst": 0, "moisst (field only)": 1, "soac": 2, "soac + stage 0": 3, "nerfacto": 4, "kiss-icp": 5}
    keys = sorted(runs, key=lambda k: (k[1], order.get(k[0], 9), k[0], k[2]))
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
    for (method, level), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], order.get(kv[0][0], 9))):
        print(f"| {method} | {level} | {len(rs)} | {mean([r['rot'][1] for r in rs]):.3f} ({max(r['rot'][2] for r in rs):.3f}) | "
              f"{mean([r['trans'][1] for r in rs]):.2f} ({max(r['trans'][2] for r in rs):.2f}) | "
              f"{mean([r['ate'][0] for r in rs]):.2f} → {mean([r['ate'][1] for r in rs]):.2f} | "
              f"{mean([r['wall'] for r in rs]):.0f} |")


if __name__ == "__main__":
    main()
