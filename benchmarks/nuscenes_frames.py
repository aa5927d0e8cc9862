"""nuScenes keyframes or sweeps: which frames MOISST should optimise on, measured on the `nuscenes` rehearsal drive.

```
.venv/bin/python benchmarks/nuscenes_frames.py                 # seed 0, factory calibration (resumable)
.venv/bin/python benchmarks/nuscenes_frames.py --seeds 0 1 --levels factory broken
```
`drivepose convert nuscenes` converts the 2 Hz keyframes by default and every sample_data with `--sweeps` (cameras
12 Hz, LiDAR 20 Hz). On the synthetic `nuscenes` drive of `rehearsal.py` (the first 30 m subsequence and 15 % more,
every sensor effect on; converted there, or here when missing), the `keyframes` scene keeps only the frames the
generator marks as keyframes (every 10th sweep, and per camera the image nearest to it; the frame files are
hard-linked, the trajectories and everything else are the same scene's). On both scenes MOISST runs with its
defaults but without time calibration (`pose.time_offsets=off`, as the rehearsal's figures), from the same start:
the kiss-icp trajectory of all sweeps, as `drivepose convert nuscenes --recover-z kiss-icp` computes it whichever
frames are converted. Reported per frame choice: the images and sweeps of the subsequence, the true extrinsic
errors, ATE and RPE on subsequence 000 (rehearsal.py's `measure_method`), wall time and peak RSS.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
from _common import RESULTS, WORK, Results
from accuracy import optimize

FRAMES = ("sweeps", "keyframes")
# Time calibration off, as in the rehearsal's figures (docs/real-data.md): the choice of frames is measured alone.
OVERRIDES = ["pose.time_offsets=off"]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--levels", nargs="+", choices=["factory", "broken"], default=["factory"])
    ap.add_argument("--frames", nargs="+", choices=FRAMES, default=list(FRAMES))
    ap.add_argument("--out", type=Path, default=RESULTS / "nuscenes_frames.json")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--rerun", action="store_true")
    args = ap.parse_args(argv)
    # what rehearsal.py's convert and measure_method read
    args.drive, args.subsequences, args.init, args.timing = "first", "000", "original", {}
    return args


def keyframes_scene(source: Path, init: str) -> Path:
    """`source` with only its keyframes (metadata `synthetic.keyframes`), frames hard-linked and renumbered, and
    its pose sets `original`, `ground_truth` and `init` copied (trajectories are by time: unchanged)."""
    target = source.with_name(source.name + "-keyframes")
    if (target / "scene.json").is_file():
        if not (target / "pose_sets" / init).is_dir():
            shutil.copytree(source / "pose_sets" / init, target / "pose_sets" / init)
        return target
    meta = json.loads((source / "scene.json").read_text())
    keep = meta["metadata"]["synthetic"]["keyframes"]
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(source, partial, ignore=lambda d, names: [
        n for n in names if (Path(d) == source and n in ("runs", "pose_sets", "sensors"))])
    for name in ("original", "ground_truth", init):
        shutil.copytree(source / "pose_sets" / name, partial / "pose_sets" / name)
    for sensor, description in meta["sensors"].items():
        indices = keep[sensor]
        src, dst = source / "sensors" / sensor, partial / "sensors" / sensor
        t = np.load(src / "timestamps_ns.npy")
        folders = ["data", *(["masks"] if description["has_masks"] else [])]
        for folder in folders:
            (dst / folder).mkdir(parents=True)
        for new, old in enumerate(indices):
            for folder in folders:
                ext = description["data_ext"] if folder == "data" else ".png"
                os.link(src / folder / f"{old:06d}{ext}", dst / folder / f"{new:06d}{ext}")
        np.save(dst / "timestamps_ns.npy", t[indices])
        description["frame_count"] = len(indices)
    meta["metadata"]["synthetic"]["keyframes"] = {s: list(range(len(v))) for s, v in keep.items()}
    meta["metadata"]["frames"] = "keyframes"
    (partial / "scene.json").write_text(json.dumps(meta, indent=1))
    os.replace(partial, target)
    return target


def subsequence_size(scene_path: Path) -> dict[str, int]:
    from drivepose import open_scene

    scene = open_scene(scene_path)
    sub = scene.subsequence("000")
    count = {s: int(sub.contains(scene.frames(s).timestamps_ns).sum()) for s in scene.sensors}
    return {"images": sum(count[c] for c in scene.cameras()), "sweeps": count[scene.reference_sensor]}


def main(argv: list[str] | None = None) -> int:
    from rehearsal import convert, measure_method, method_row

    args = parse_args(argv)
    results = Results(args.out, "nuscenes_frames")
    rows, failed = [], False
    for level in args.levels:
        for seed in args.seeds:
            sweeps = convert(args, results, "nuscenes", level, seed)
            kiss = optimize(sweeps, {"step": "optimize", "method": "kiss-icp", "preset": "nuscenes", "level": level,
                                     "seed": seed, "subsequences": "000", "init": "original", "budget": "default",
                                     "overrides": []}, False)["name"]
            for frames in args.frames:
                scene_path = sweeps if frames == "sweeps" else keyframes_scene(sweeps, kiss)
                config = {"step": "optimize", "method": "moisst", "preset": "nuscenes", "level": level, "seed": seed,
                          "frames": frames, "subsequences": "000", "init": kiss, "budget": "default",
                          "overrides": OVERRIDES}
                entry = results.measured(config, lambda: {**measure_method(args, scene_path, config),
                                                          **subsequence_size(scene_path)}, args.rerun)
                n = entry["numbers"]
                failed |= n.get("status") == "failed"
                rows.append(method_row("nuscenes", level, seed, f"moisst on {frames}", n)
                            + (f" {n['images']} images, {n['sweeps']} sweeps |" if "images" in n else ""))
                print(rows[-1], flush=True)
    from rehearsal import HEADER

    print(f"\n{HEADER}\n" + "\n".join(rows))
    print(f"\nresults: {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
