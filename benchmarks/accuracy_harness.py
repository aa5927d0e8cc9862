"""Shared harness of the accuracy benchmarks: cached synthetic scenes, errors against ground truth, table rows, and
independent, resumable runs.

```python
from accuracy_harness import synthetic_scene, pose_errors, format_row, HEADER, ResultsFile, guarded_run
path = synthetic_scene(Path("/tmp/drivepose-bench-scenes"), "tiny", seed=0, overrides=["extrinsic_rotation_deg=5"])
errors = pose_errors(scene, pose_set, scene.pose_set("ground_truth"))
results = ResultsFile(out / "optimizers_tiny.json", key=("method", "level", "seed"))  # reads a previous run's file
outcome = guarded_run(lambda progress: optimizer.run(scene, init, subs, None, progress), progress)
results.add({"method": ..., **outcome.entry()})  # atomic rewrite of the whole file after every run
```
A run that raises does not stop the benchmark: `guarded_run` records the error (type, the one-line message and
its what / where / fix parts) and where the optimizer was (the innermost progress task open when it raised and how
far it had advanced, e.g. `moisst calibration (120/300 done)`); `format_failure_row` prints it as a table row
("diverged in ..."). `DriveposeError`s (a diverged optimizer, a missing input) are outcomes; any other exception
is recorded with its traceback and flagged `unexpected` (a bug to look at).
Every error is computed the same way for every optimizer, whether it keeps the rig (MOISST, SOAC, KISS-ICP) or
breaks it with per-image poses (nerfacto), so the numbers are comparable side by side:
- `extrinsic`: per non-reference sensor, the error of the pose set's `T_rig_from_sensor` (for a per-image method,
  its derived mean extrinsic);
- `per_image`: per camera, the error of `T_world_from_camera` at every frame of that camera
  (`drivepose.compare.compare_pose_sets`, which reads per-frame overrides), mean over frames;
- `ate_cm`: the rig trajectory's ATE after rigid alignment (RMSE, `compare_pose_sets`);
- `rig_spread`: per camera, the RMS over frames of the rotation / translation between the extrinsic each frame
  implies (inv(T_world_from_rig(t)) . T_world_from_camera(t)) and their mean: 0 for a rig-consistent pose set.
Ground truth is read here only; optimizers never see it.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose.geometry import se3


def synthetic_scene(scenes_dir: Path, preset: str, seed: int, overrides: Iterable[str] = ()) -> Path:
    """Path of the synthetic scene (converted once, then cached under `scenes_dir`, keyed by the overrides)."""
    from drivepose.config import build_config
    from drivepose.progress import NullProgress
    from drivepose_adapters.synthetic import SyntheticAdapter

    overrides = sorted(overrides)
    tag = "-" + hashlib.sha256(json.dumps(overrides).encode()).hexdigest()[:8] if overrides else ""
    path = Path(scenes_dir) / f"{preset}-seed{seed}{tag}"
    if not (path / "scene.json").exists():
        config = build_config(SyntheticAdapter.Config, {"preset": preset, "seed": seed}, overrides)
        SyntheticAdapter(config).convert(None, None, path, NullProgress())
    return path


def rig_spread(scene, pose_set) -> dict[str, dict[str, float]]:
    out = {}
    for cam in scene.cameras():
        ts = scene.frames(cam).timestamps_ns
        T = se3.inverse(pose_set.T_world_from_rig(ts, outside="clamp")) @ pose_set.T_world_from_sensor(
            cam, ts, outside="clamp")
        R_mean = Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix()
        T_mean = se3.make(R_mean, T[:, :3, 3].mean(axis=0))
        rot, trans = se3.relative_error(T, np.broadcast_to(T_mean, T.shape))
        out[cam] = {"rot_deg": float(np.sqrt(np.mean(rot ** 2))), "trans_cm": float(100 * np.sqrt(np.mean(trans ** 2)))}
    return out


def pose_errors(scene, pose_set, gt) -> dict:
    from drivepose.compare import compare_pose_sets

    c = compare_pose_sets(pose_set, gt)
    ext = {s: {"rot_deg": float(v["rotation_deg"]), "trans_cm": float(100 * v["translation_m"])}
           for s, v in c["extrinsics"].items() if s != gt.reference_sensor}
    per_image = {s: {"rot_deg": float(c["sensors"][s]["rotation_deg_mean"]),
                     "trans_cm": float(100 * c["sensors"][s]["translation_m_mean"])} for s in scene.cameras()}
    spread = rig_spread(scene, pose_set)
    return {
        "extrinsic": ext, "per_image": per_image, "rig_spread": spread,
        "ate_cm": float(100 * c["trajectory"]["ate_aligned_rmse_m"]),
        "summary": {
            "ext_rot_median": float(np.median([v["rot_deg"] for v in ext.values()])),
            "ext_rot_max": float(np.max([v["rot_deg"] for v in ext.values()])),
            "ext_trans_median": float(np.median([v["trans_cm"] for v in ext.values()])),
            "ext_trans_max": float(np.max([v["trans_cm"] for v in ext.values()])),
            "image_rot_mean": float(np.mean([v["rot_deg"] for v in per_image.values()])),
            "image_trans_mean": float(np.mean([v["trans_cm"] for v in per_image.values()])),
            "spread_rot_max": float(np.max([v["rot_deg"] for v in spread.values()])),
            "spread_trans_max": float(np.max([v["trans_cm"] for v in spread.values()])),
        },
    }


HEADER = ("| method | level | seed | ext. rot deg median (max) | ext. trans cm median (max) | per-image rot deg | "
          "per-image trans cm | ATE cm | rig spread deg / cm (max) | wall s |\n"
          "|---|---|---|---|---|---|---|---|---|---|")


def format_row(method: str, level: str, seed: int, before: dict, after: dict, wall_s: float) -> str:
    b, a = before["summary"], after["summary"]
    return (f"| {method} | {level} | {seed} | {b['ext_rot_median']:.2f} → {a['ext_rot_median']:.2f} "
            f"({a['ext_rot_max']:.2f}) | {b['ext_trans_median']:.1f} → {a['ext_trans_median']:.1f} "
            f"({a['ext_trans_max']:.1f}) | {b['image_rot_mean']:.2f} → {a['image_rot_mean']:.2f} | "
            f"{b['image_trans_mean']:.1f} → {a['image_trans_mean']:.1f} | {before['ate_cm']:.1f} → "
            f"{after['ate_cm']:.1f} | {a['spread_rot_max']:.2f} / {a['spread_trans_max']:.1f} | {wall_s:.0f} |")


# --- independent, resumable runs --------------------------------------------------------------------------------
class TrackingProgress:
    """A progress sink that forwards to `inner` and remembers, for the last exception that left a task's block, the
    tasks open where it was raised and how far each had advanced: where a failed run was."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.open: list[dict[str, Any]] = []
        self.failed_in: list[dict[str, Any]] | None = None
        self.failed_in_exception: BaseException | None = None

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None):
        state = {"task": description, "done": 0.0, "total": total}
        self.open.append(state)
        try:
            with self.inner.task(description, total) as inner_task:
                yield _TrackedTask(inner_task, state)
        except BaseException as e:
            if e is not self.failed_in_exception:  # the innermost task sees it first; the outer ones keep that
                self.failed_in, self.failed_in_exception = [dict(s) for s in self.open], e
            raise
        finally:
            self.open = [s for s in self.open if s is not state]

    def log(self, message: str) -> None:
        self.inner.log(message)


class _TrackedTask:
    def __init__(self, inner: Any, state: dict[str, Any]):
        self.inner, self.state = inner, state

    def advance(self, n: float = 1, **fields: Any) -> None:
        self.state["done"] += n
        self.inner.advance(n, **fields)

    def update(self, **fields: Any) -> None:
        self.inner.update(**fields)


def _at(tasks: Sequence[dict[str, Any]] | None) -> str | None:
    """`moisst calibration (120/300 done)` for the innermost task (None outside any task); optimizers advance
    their progress every `log_every` iterations, so the failing iteration is at most that much later."""
    if not tasks:
        return None
    t = tasks[-1]
    done = f"{t['done']:g}" + (f"/{t['total']:g}" if t["total"] is not None else "")
    return f"{t['task']} ({done} done)"


@dataclass
class Outcome:
    """What `guarded_run` returns: the result, or the failure; and the wall time either way."""

    wall_s: float
    result: Any = None
    failure: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        return self.failure is None

    def entry(self) -> dict[str, Any]:
        return {"status": "ok" if self.ok else "failed", "wall_s": self.wall_s,
                **({} if self.ok else {"failure": self.failure})}


def guarded_run(fn: Callable[[Any], Any], progress: Any) -> Outcome:
    """`fn(progress)` with a tracking progress; an exception (not KeyboardInterrupt) becomes `Outcome.failure`."""
    from drivepose.errors import DriveposeError

    tracking = TrackingProgress(progress)
    t0 = time.perf_counter()
    try:
        result = fn(tracking)
    except Exception as e:  # noqa: BLE001  (every failure is recorded; the benchmark goes on)
        tasks = tracking.failed_in if tracking.failed_in_exception is e else None  # None: raised outside any task
        failure: dict[str, Any] = {"type": type(e).__name__, "message": str(e), "at": _at(tasks),
                                   "tasks": tasks or []}
        if isinstance(e, DriveposeError):
            failure.update(what=e.what, where=e.where, fix=e.fix)
        else:
            failure.update(unexpected=True, traceback=traceback.format_exc())
        return Outcome(time.perf_counter() - t0, failure=failure)
    return Outcome(time.perf_counter() - t0, result=result)


def _result_relevant(name: str, value: Any) -> Any:
    """A key field as it bears on the result: a config without the fields that only change how a run executes
    (`EXECUTION_ONLY_FIELDS`: a new such field must not rerun the runs recorded before it existed)."""
    from drivepose.nerf.config import EXECUTION_ONLY_FIELDS

    if name == "config" and isinstance(value, dict):
        return {k: v for k, v in value.items() if k not in EXECUTION_ONLY_FIELDS}
    return value


@dataclass
class ResultsFile:
    """A JSON list of run entries, rewritten atomically after every `add`; entries with equal `key` fields are one
    run (a rerun replaces it). A previous run's file is read at creation, so a benchmark can skip what is done."""

    path: Path
    key: tuple[str, ...]
    entries: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self):
        from drivepose.errors import DriveposeError

        self.path = Path(self.path)
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text())
            except json.JSONDecodeError as e:
                raise DriveposeError(f"cannot read the previous results ({e})", str(self.path),
                                     "delete the file or choose another --tag / --out") from None
            if not isinstance(data, list):
                raise DriveposeError("previous results are not a JSON list of runs", str(self.path),
                                     "delete the file or choose another --tag / --out")
            self.entries = data

    def _key_of(self, entry: dict[str, Any]) -> str:
        return json.dumps([_result_relevant(k, entry.get(k)) for k in self.key], default=str)

    def get(self, **key: Any) -> dict[str, Any] | None:
        k = self._key_of(key)
        return next((e for e in self.entries if self._key_of(e) == k), None)

    def add(self, entry: dict[str, Any]) -> None:
        from drivepose.atomic import write_text

        k = self._key_of(entry)
        self.entries = [e for e in self.entries if self._key_of(e) != k] + [entry]
        write_text(self.path, json.dumps(self.entries, indent=2, default=str))


def format_failure_row(method: str, level: str, seed: int, before: dict, failure: dict, wall_s: float) -> str:
    """A table row for a failed run: what it was, where it stopped (the message itself goes below the table)."""
    verb = "diverged" if failure["type"] == "OptimizerDivergedError" else f"failed ({failure['type']})"
    at = f" in {failure['at']}" if failure.get("at") else ""
    b = before["summary"]
    return (f"| {method} | {level} | {seed} | {b['ext_rot_median']:.2f} → **{verb}{at}** | "
            f"{b['ext_trans_median']:.1f} → — | {b['image_rot_mean']:.2f} → — | {b['image_trans_mean']:.1f} → — | "
            f"{before['ate_cm']:.1f} → — | — | {wall_s:.0f} |")
