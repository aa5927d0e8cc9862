"""Probe of MOISST's photometric stage alone (drivepose/nerf/photometric.py): accuracy and loss landscape.

Stage 0 only (no field), so one configuration costs minutes instead of a whole MOISST run.

```
.venv/bin/drivepose convert synthetic --out /tmp/exp/def0 --preset default --seed 0
.venv/bin/python benchmarks/photometric_probe.py /tmp/exp/def0 ground_truth align photometric_iterations=400
.venv/bin/python benchmarks/photometric_probe.py /tmp/exp/def0 ground_truth landscape --sigma 0.5 --step-deg 0.05
```
`align`: runs the stage, prints per camera (rotation deg, translation cm) before -> after and the medians as one
JSON line. `landscape`: the loss at ground truth +- k steps about each camera's rotation axes (camera frame) and
translation axes, holding the other cameras at the start: where is each 1-D minimum? Ground truth is read here
only; the stage never sees it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from moisst_calibration_probe import PrintProgress  # noqa: E402

from drivepose.config import build_config  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose_optimizers.moisst import Config  # noqa: E402
from drivepose_optimizers.moisst.optimizer import MoisstRun  # noqa: E402


def extrinsic_errors(run: MoisstRun, init, truth) -> dict:
    twists = (run.extrinsic.params.detach() * run.extrinsic.units).cpu().double().numpy()
    out = {}
    for s, i in run.extrinsic.index.items():
        if s not in run.cameras:
            continue
        tw = twists[0, i]
        T = init.extrinsics[s] @ se3.from_rotvec_translation(tw[3:], tw[:3])
        r0, t0 = se3.relative_error(init.extrinsics[s], truth.extrinsics[s])
        r1, t1 = se3.relative_error(T, truth.extrinsics[s])
        out[s] = [round(float(r0), 4), round(100 * float(t0), 3), round(float(r1), 4), round(100 * float(t1), 3)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("init")
    ap.add_argument("mode", choices=["align", "landscape"])
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--sigma", type=float, default=0.5)
    ap.add_argument("--step-deg", type=float, default=0.05)
    ap.add_argument("--step-cm", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--subsequences", type=int, default=0, help="use only the first N subsequences (0: all)")
    ap.add_argument("--ps", action="append", default=[], help="PhotometricSettings field=value (a probe knob)")
    a = ap.parse_args()
    if a.ps:  # the stage builds its settings from the config; these knobs are not config fields
        import dataclasses

        import drivepose.nerf.photometric as photometric

        base_cls, extra = photometric.PhotometricSettings, dict(kv.split("=", 1) for kv in a.ps)
        unknown = sorted(set(extra) - {f.name for f in dataclasses.fields(base_cls)})
        if unknown:
            ap.error(f"--ps: no PhotometricSettings field {', '.join(unknown)} (drivepose/nerf/photometric.py)")
        extra = {k: type(getattr(base_cls(), k))(v) for k, v in extra.items()}

        def patched(**kw):
            return base_cls(**{**kw, **extra})

        photometric.PhotometricSettings = patched
    scene = open_scene(a.scene)
    init, truth = scene.pose_set(a.init), scene.pose_set("ground_truth")
    cfg = build_config(Config, None, ["photometric_init=true", *a.overrides])
    subs = scene.subsequences()
    if a.subsequences:
        subs = subs[: a.subsequences]
    t0 = time.time()
    run = MoisstRun(cfg, scene, init, subs, None, PrintProgress())
    if a.mode == "align":
        run.photometric_stage()
        cams = extrinsic_errors(run, init, truth)
        print(json.dumps({"init": a.init, "overrides": a.overrides, "wall_s": round(time.time() - t0, 1),
                          "cameras_rot_deg_trans_cm_before_after": cams,
                          "median_rot_deg": float(np.median([v[2] for v in cams.values()])),
                          "median_trans_cm": float(np.median([v[3] for v in cams.values()])),
                          "levels": [{k: v for k, v in lv.items() if k != "corrections"}
                                     for lv in run.records["photometric"]["log"]]}))
        return
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings

    settings = PhotometricSettings(max_points=cfg.photometric_points)
    problems = []
    for i, s in enumerate(subs):  # data and occupancy only: no field is needed
        data = run.data(s)
        problems.append(PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=cfg.seed + i))
    ext = run.extrinsic
    for pb in problems:
        pb.update_visibility(ext, 0)
    n_cam = len(run.cameras)
    ones, zeros = torch.ones(n_cam, 3), torch.zeros(n_cam, 3)

    def total() -> float:
        with torch.no_grad():
            parts = [pb.loss(ext, 0, a.sigma, ones, zeros) for pb in problems]
        return float(sum(p * m for p, m in parts) / max(1, sum(m for _, m in parts)))

    base = ext.params.detach().clone()
    result = {}
    for cam in run.cameras:
        i = ext.index[cam]
        for axis in range(6):
            is_rot = axis >= 3
            unit = float(ext.units[axis])
            step = (np.radians(a.step_deg) if is_rot else a.step_cm / 100.0) / unit
            values = []
            for k in range(-a.steps, a.steps + 1):
                with torch.no_grad():
                    ext.params.copy_(base)
                    ext.params[0, i, axis] += k * step
                values.append(total())
            with torch.no_grad():
                ext.params.copy_(base)
            v = np.array(values)
            ks = np.arange(-a.steps, a.steps + 1)
            c2, c1, _ = np.polyfit(ks, v, 2)  # parabola: its vertex is the 1-D minimum
            vertex = -c1 / (2 * c2) if c2 > 0 else float("nan")
            name = ["tx", "ty", "tz", "rx", "ry", "rz"][axis]
            result[f"{cam}.{name}"] = {"vertex": round(float(vertex) * (a.step_deg if is_rot else a.step_cm), 4),
                                       "unit": "deg" if is_rot else "cm", "curvature": float(c2),
                                       "values": [round(x, 6) for x in values]}
            print(cam, name, result[f"{cam}.{name}"]["vertex"], result[f"{cam}.{name}"]["unit"], flush=True)
    print(json.dumps({"sigma": a.sigma, "landscape": result, "wall_s": round(time.time() - t0, 1)}))


if __name__ == "__main__":
    main()
