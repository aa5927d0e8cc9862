"""How convert, optimize and evaluate grow with the work: frames, image size, cameras.

```
.venv/bin/python benchmarks/scaling.py                      # every axis (resumable), then the table and the PNG
.venv/bin/python benchmarks/scaling.py --axes frames        # one axis
.venv/bin/python benchmarks/scaling.py --report             # table and PNG from the results file only
```
Each point is one synthetic scene holding ONE subsequence over the whole drive (so a longer drive is a longer
subsequence, the case where a step quadratic in frames would show), and three timed subprocesses, each with its
wall time and peak RSS:
- `convert`: `drivepose convert synthetic` (rendering);
- `optimize`: `drivepose optimize --method moisst` on the `short` budget of `_common.OPTIMIZER_BUDGETS` (fixed
  iterations: what grows is loading, preprocessing, the photometric alignment and the acceptance test);
- `evaluate`: `drivepose evaluate --poses original` with one metric per family (`reprojection`: SIFT, matching and
  triangulation; `p2m`: the mesh; `psnr`: an NVS fit on its `quick` demo budget).
Axes (the `kitti360` rig unless said):
- `frames`: x1, x2, x4 of `--frames` frames (the drive grows with them at the preset's speed), image scale 0.25;
- `image`: image scale 0.25, 0.5, 1 (native 1408x376), the optimizer and the NVS fit working at the 0.25 size
  (`images.downscale` = 4 x scale): what the native images cost once they are downscaled;
- `cameras`: the `nuscenes` rig with 2 and 6 cameras, image scale 0.25.
The report fits, per axis and step, the exponent b of time ~ size^b (least squares in log-log), the exponent of the
part that grows (time = a + c size^b, from the differences of three points: a fixed cost does not flatten it) and
draws `results/scaling.png`. Target: b <= 1.1 in frames for every step, near 0 for optimize in image size.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from _common import RESULTS, WORK, Results, drivepose, optimizer_overrides

STEPS = ("convert", "optimize", "evaluate")
EVALUATE_METRICS = "reprojection,p2m,psnr"
SPEED_FRAMES_PER_M = {"kitti360": 208 / 155.0, "nuscenes": 381 / 95.0}  # the presets' drives


def points(axis: str, frames: int) -> list[dict[str, Any]]:
    """The scene options of each point of `axis`, with its size along the axis."""
    if axis == "frames":
        return [{"preset": "kitti360", "frames": frames * k, "image_scale": 0.25, "cameras": 2, "size": k}
                for k in (1, 2, 4)]
    if axis == "image":
        return [{"preset": "kitti360", "frames": frames, "image_scale": s, "cameras": 2, "size": s}
                for s in (0.25, 0.5, 1.0)]
    if axis == "cameras":
        return [{"preset": "nuscenes", "frames": frames * 2, "image_scale": 0.25, "cameras": n, "size": n}
                for n in (2, 6)]
    raise SystemExit(f"unknown axis {axis!r}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--axes", nargs="+", choices=["frames", "image", "cameras"], default=["frames", "image", "cameras"])
    ap.add_argument("--frames", type=int, default=24, help="frames of the x1 point")
    ap.add_argument("--steps", nargs="+", choices=STEPS, default=list(STEPS))
    ap.add_argument("--out", type=Path, default=RESULTS / "scaling.json")
    ap.add_argument("--png", type=Path, default=RESULTS / "scaling.png")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--rerun", action="store_true")
    ap.add_argument("--report", action="store_true", help="only the table and the PNG from --out")
    return ap.parse_args(argv)


def scene_options(p: dict[str, Any]) -> list[str]:
    length = p["frames"] / SPEED_FRAMES_PER_M[p["preset"]]
    options = {"frames": p["frames"], "length_m": round(length, 2), "subsequence_length_m": round(0.98 * length, 2),
               "image_scale": p["image_scale"], "cameras": p["cameras"]}
    return [a for k, v in options.items() for a in ("--set", f"{k}={v}")]


def run_point(args: argparse.Namespace, axis: str, p: dict[str, Any]) -> dict[str, Any]:
    """Convert, optimize and evaluate one point; each step's wall time and peak RSS."""
    name = f"scaling-{p['preset']}-f{p['frames']}-s{p['image_scale']:g}-c{p['cameras']}"
    scene = (args.work / "scenes" / name).resolve()
    out: dict[str, Any] = {}
    if "convert" in args.steps or not (scene / "scene.json").is_file():
        run = drivepose(["convert", "synthetic", "--out", str(scene), "--overwrite", "--preset", p["preset"],
                         *scene_options(p)])
        out["convert"] = {"wall_s": run.wall_s, "peak_rss_mb": run.peak_rss_mb}
    if "optimize" in args.steps:
        sets = optimizer_overrides("short", "moisst")
        if axis == "image":
            sets.append(f"images.downscale={round(4 * p['image_scale'])}")
        run = drivepose(["optimize", str(scene), "--method", "moisst", "--overwrite",
                         *[a for o in sets for a in ("--set", o)]])
        out["optimize"] = {"wall_s": run.wall_s, "peak_rss_mb": run.peak_rss_mb}
    if "evaluate" in args.steps:
        sets = [f"psnr.{o}" for o in ("iterations=30", "camera_rays=1024", "lidar_rays=512")]
        if axis == "image":
            sets.append(f"psnr.images.downscale={round(4 * p['image_scale'])}")
        run = drivepose(["evaluate", str(scene), "--poses", "original", "--metrics", EVALUATE_METRICS, "--force",
                         *[a for o in sets for a in ("--set", o)]])
        out["evaluate"] = {"wall_s": run.wall_s, "peak_rss_mb": run.peak_rss_mb}
    return out


def exponent(sizes: list[float], values: list[float]) -> float | None:
    """b of value ~ size^b, least squares in log-log."""
    pts = [(math.log(s), math.log(v)) for s, v in zip(sizes, values) if v and v > 0]
    if len(pts) < 2:
        return None
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sxx if sxx else None


def growth_exponent(sizes: list[float], values: list[float], min_growth: float = 0.2) -> float | None:
    """b of the part that grows, for value = a + c size^b on three sizes in one ratio r: the fixed cost a (start-up,
    imports, fixed iteration budgets) cancels in the differences, (v3 - v2) / (v2 - v1) = r^b. The plain log-log
    exponent reads a step with a large fixed cost as flatter than it grows. None where the first step grows by less
    than `min_growth` of its value: a difference within the timing noise would make the ratio noise."""
    if len(sizes) != 3 or not math.isclose(sizes[2] / sizes[1], sizes[1] / sizes[0], rel_tol=1e-6):
        return None
    d1, d2 = values[1] - values[0], values[2] - values[1]
    if d1 <= min_growth * values[0] or d2 <= 0:
        return None
    return math.log(d2 / d1) / math.log(sizes[1] / sizes[0])


def _fmt(b: float | None) -> str:
    return "-" if b is None else f"{b:.2f}"


def report(entries: list[dict[str, Any]], axes: list[str], png: Path | None = None) -> str:
    """The table of every axis and step; with `png`, the plot too."""
    lines = ["| axis | step | sizes | wall s | peak RSS MB | exponent (time) | exponent of the growing part (time) "
             "| exponent (RSS) |", "|---|---|---|---|---|---|---|---|"]
    series: dict[str, dict[str, tuple[list, list, list]]] = {}
    for axis in axes:
        points = sorted((e for e in entries if e["config"]["axis"] == axis and e["numbers"].get("status") != "failed"),
                        key=lambda e: e["config"]["size"])
        for step in STEPS:
            got = [(e["config"]["size"], e["numbers"][step]) for e in points if step in e["numbers"]]
            if not got:
                continue
            sizes = [s for s, _ in got]
            wall = [n["wall_s"] for _, n in got]
            rss = [n["peak_rss_mb"] for _, n in got]
            series.setdefault(axis, {})[step] = (sizes, wall, rss)
            lines.append(f"| {axis} | {step} | {', '.join(f'{s:g}' for s in sizes)} | "
                         f"{', '.join(f'{w:.0f}' for w in wall)} | {', '.join(f'{m:.0f}' for m in rss)} | "
                         f"{_fmt(exponent(sizes, wall))} | {_fmt(growth_exponent(sizes, wall))} | "
                         f"{_fmt(exponent(sizes, rss))} |")
    if series and png is not None:
        draw(series, png)
    return "\n".join(lines)


def draw(series: dict[str, dict[str, tuple[list, list, list]]], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    from drivepose.atomic import write_bytes

    labels = {"frames": "frames (x the first point)", "image": "image scale (1 = native)", "cameras": "cameras"}
    fig, axs = plt.subplots(1, len(series), figsize=(4.2 * len(series), 3.6), squeeze=False)
    for ax, (axis, steps) in zip(axs[0], series.items()):
        for step, (sizes, wall, _) in steps.items():
            ax.plot(sizes, wall, "o-", label=step)
        s0, s1 = min(min(v[0]) for v in steps.values()), max(max(v[0]) for v in steps.values())
        ref = max(v[1][0] for v in steps.values())
        ax.plot([s0, s1], [ref, ref * s1 / s0], "k:", lw=1, label="linear")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(sorted({x for v in steps.values() for x in v[0]}), minor=False)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(labels[axis])
        ax.set_ylabel("wall time s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes(png, buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    results = Results(args.out, "scaling")
    failed = False
    if not args.report:
        for axis in args.axes:
            for p in points(axis, args.frames):
                config = {"axis": axis, **p, "steps": sorted(args.steps)}
                entry = results.measured(config, lambda: run_point(args, axis, p), args.rerun)
                failed |= entry["numbers"].get("status") == "failed"
                print(axis, p, entry["numbers"], flush=True)
    print(report(results.entries, args.axes, args.png))
    print(f"\nresults: {args.out}\nplot: {args.png}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
