"""Where is MOISST's remaining trajectory error? ATE split into along-track / lateral / vertical and smooth / rough.

For the checkpoints of `moisst_trajectory_probe.py` (its `stage1`, `stage2` and variant workdirs), this assembles
the pose set each one holds (the trajectory corrections `T_cor` stored at the end of its last stage; extrinsics are
not looked at) and, per subsequence, aligns its rig positions rigidly to the ground truth (as the ATE of
`moisst_accuracy.py`) and splits the residual:
- by direction: along the ground-truth track (the direction of travel), lateral (horizontal, across), vertical;
- by time scale: smooth = a 5-frame moving average (drift-like), rough = the rest (frame-to-frame jitter).
Each part is an RMS in cm. Nothing is trained; a checkpoint is read from a copy.

```
T=/tmp/exp/traj0; .venv/bin/python benchmarks/moisst_ate_probe.py /tmp/exp/def0 $T/stage1 $T/stage2
```
Ground truth is read here only.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parent))
from moisst_accuracy import decompose  # noqa: E402
from moisst_trajectory_probe import _stage1_key  # noqa: E402

import drivepose.nerf.stages as stages  # noqa: E402
from drivepose.config import build_config  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402
from drivepose_optimizers.moisst.optimizer import MoisstRun  # noqa: E402

def checkpoint_pose_set(scene, init, workdir: Path, config):
    """The pose set a checkpoint holds (a copy is restored; nothing runs)."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "work"
        shutil.copytree(workdir, work)
        run = MoisstRun(config, scene, init, scene.subsequences(), work, NullProgress())
        if not run.restore():
            raise SystemExit(f"{workdir}: no checkpoint of this scene and config")
        return run.result(0.0).pose_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene")
    ap.add_argument("workdirs", nargs="+", type=Path)
    ap.add_argument("--init", default="original")
    ap.add_argument("--set", action="append", default=[], help="the probe's variant overrides (checkpoint key)")
    a = ap.parse_args()
    stages.run_key = _stage1_key  # the key the trajectory probe's checkpoints were written with
    scene = open_scene(a.scene)
    init, gt = scene.pose_set(a.init), scene.pose_set("ground_truth")
    config = build_config(MoisstOptimizer.Config, None, [*a.set, "stage=both", "acceptance_check=false"])
    ts = gt.trajectory.timestamps_ns
    sets = [("input", init)] + [(str(w), checkpoint_pose_set(scene, init, w, config)) for w in a.workdirs]
    for name, pose_set in sets:
        for sub in scene.subsequences():
            m = (ts >= sub.start_ns) & (ts <= sub.end_ns)
            row = decompose(pose_set.T_world_from_rig(ts[m])[:, :3, 3], gt.trajectory.positions[m])
            print(json.dumps({"pose_set": name, "subsequence": sub.id, **row}), flush=True)


if __name__ == "__main__":
    main()
