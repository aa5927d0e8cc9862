"""Run an optimizer plugin on a scene and write its poses as a new pose set (the library side of `drivepose optimize`).

```python
from drivepose.optimization import run_optimizer

summary = run_optimizer("scenes/demo", "kiss-icp", overrides=["anchor=smooth"], progress=progress)
summary["pose_set"], summary["path"], summary["changes"]
```
The run folder `SCENE/runs/<out_poses>/` holds the optimizer's checkpoints (a rerun with the same settings resumes),
the config (`config.yaml`, reusable with `--config`) and `record.json` (the optimizer's record, wall time, versions).
`overwrite=True` replaces an existing pose set of that name and starts the run from scratch. Used by
`drivepose optimize` and `drivepose bench`.
"""
from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Iterable

from .errors import DriveposeError, OptimizerDivergedError, PluginError

POSE_SET_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
# Config keys that do not change what a checkpoint means (a run may resume on another device).
RESUME_INDEPENDENT = ("device",)


class InvalidArgumentError(DriveposeError):
    """An argument of `run_optimizer` is invalid; `param` names the CLI option (the CLI makes it a usage error)."""

    def __init__(self, what: str, param: str, fix: str | None = None):
        self.param = param
        super().__init__(what, param, fix)


def config_fields(config_cls: type) -> set[str]:
    import dataclasses

    return {f.name for f in dataclasses.fields(config_cls)}


def check_run_dir(run_dir: Path, identity: dict[str, Any], overwrite: bool,
                  defaults: dict[str, Any] | None = None) -> None:
    """Refuse to resume checkpoints that belong to a different run; `overwrite` starts afresh. A config key that
    the saved config lacks (an option added after the checkpoint was written) counts as its value in `defaults`,
    so a run resumes across such an addition unless the option is set to something else."""
    import yaml

    if not run_dir.exists():
        return
    if overwrite:
        _clear_run_dir(run_dir)
        return
    saved = run_dir / "config.yaml"
    if not saved.is_file():
        return
    try:
        previous = yaml.safe_load(saved.read_text()) or {}
    except yaml.YAMLError:
        previous = {}
    before = {**(previous.get("run") or {}), "config": previous.get("config")}
    if isinstance(before.get("config"), dict):
        before["config"] = {k: v for k, v in _with_missing(before["config"], defaults or {}).items()
                            if k not in RESUME_INDEPENDENT}
    if before != identity:
        changed = sorted(k for k in identity if before.get(k) != identity[k])
        raise DriveposeError(f"the run folder holds checkpoints of a run with different {', '.join(changed)}",
                             str(run_dir), "pass --overwrite to start afresh, or choose another --out-poses")


def _clear_run_dir(run_dir: Path) -> None:
    """Remove the checkpoints and config of a run, keeping `record.json`: it describes the pose set that stays in
    place until the new run writes its own (a run killed meanwhile leaves the old pose set with its record)."""
    for p in run_dir.iterdir():
        if p.name == "record.json":
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    if not any(run_dir.iterdir()):
        run_dir.rmdir()


def _default_config(optimizer_cls: type) -> dict[str, Any] | None:
    from .config import config_to_dict

    try:
        return config_to_dict(optimizer_cls.Config())
    except TypeError:  # a plugin config without defaults for every field
        return None


def _with_missing(saved: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """`saved` with the keys it lacks taken from `defaults`, in nested sections too."""
    out = dict(saved)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(out[key], dict) and isinstance(value, dict):
            out[key] = _with_missing(out[key], value)
    return out


def pose_changes(init: Any, result: Any) -> dict[str, Any]:
    """How far the result moved from the init: per-sensor extrinsic and mean trajectory change."""
    import numpy as np

    from .geometry import se3

    out: dict[str, Any] = {"extrinsics": {}}
    for sensor in sorted(result.extrinsics):
        rot, trans = se3.relative_error(result.extrinsics[sensor], init.extrinsics[sensor])
        out["extrinsics"][sensor] = {"rotation_deg": float(rot), "translation_m": float(trans)}
    t = init.trajectory.timestamps_ns
    rot, trans = se3.relative_error(result.T_world_from_rig(t, outside="clamp"), init.trajectory.T_world_from_x)
    out["trajectory"] = {"mean_rotation_deg": float(np.mean(rot)), "mean_translation_m": float(np.mean(trans)),
                         "max_translation_m": float(np.max(trans))}
    return out


def check_poses(pose_set: Any, method: str) -> None:
    """Finite (else `OptimizerDivergedError`) and rigid (else `PluginError`), before anything is written."""
    import numpy as np

    from .geometry import se3

    arrays = [(f"extrinsic {s}", T) for s, T in pose_set.extrinsics.items()]
    arrays.append(("trajectory", pose_set.trajectory.T_world_from_x))
    arrays += [(f"per-frame poses of {s}", t.T_world_from_x) for s, t in pose_set.sensor_trajectories.items()]
    for label, T in arrays:
        T = np.asarray(T, dtype=np.float64)
        if not np.isfinite(T).all():
            raise OptimizerDivergedError(f"optimizer {method!r} returned non-finite poses ({label}); nothing was "
                                         f"written", f"method {method}",
                                         "lower the learning rate or check the init poses (--set ...)")
        # A non-rigid pose on disk would make the whole scene fail validation on open: refuse it here.
        if not se3.is_rigid(T.reshape(-1, 4, 4), atol=1e-5).all():
            raise PluginError(f"optimizer {method!r} returned poses that are not rigid transforms ({label}); "
                              f"nothing was written", f"method {method}",
                              "the optimizer should orthonormalize rotations (drivepose.geometry.se3.orthonormalize)")


def optimizer_config(method: str, config_file: Path | None = None, overrides: Iterable[str] = (),
                     device: str | None = None, stage: str | None = None,
                     warn: Callable[[str], None] | None = None) -> tuple[type, Any]:
    """The optimizer class of `method` and its config (defaults, then `config_file`, `device`/`stage`, overrides)."""
    from .config import load_config
    from .plugins import load_plugin

    optimizer_cls = load_plugin("optimizer", method)
    fields = config_fields(optimizer_cls.Config)
    implied = []
    if device is not None:
        if "device" in fields:
            implied.append(f"device={device}")
        elif warn is not None:
            warn(f"warning: optimizer {method!r} has no device option; --device {device} is ignored")
    if stage is not None:
        if "stage" not in fields:
            raise InvalidArgumentError(f"optimizer {method!r} has no stage option", "--stage")
        implied.append(f"stage={stage}")
    return optimizer_cls, load_config(optimizer_cls.Config, config_file, implied + list(overrides))


def run_optimizer(scene_path: str | Path, method: str, init: str = "original", subsequences: Any = "all",
                  config_file: Path | None = None, overrides: Iterable[str] = (), out_poses: str | None = None,
                  overwrite: bool = False, device: str | None = None, stage: str | None = None,
                  progress: Any = None, warn: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run optimizer `method` on the scene at `scene_path` from pose set `init` and write pose set `out_poses`
    (default: the method name). Returns a JSON-ready summary: pose_set, path, method, init, subsequences,
    wall_time_s, config, record, changes, config_hash.

    Raises `InvalidArgumentError` for a bad name/option, `DriveposeError` when the pose set exists (unless
    `overwrite`), `PluginError` / `OptimizerDivergedError` when the optimizer returns unusable poses (nothing is
    written then).
    """
    from . import __version__, open_scene
    from .atomic import write_text
    from .config import config_hash, config_to_dict, git_commit, save_config
    from .evaluation.runner import jsonable, select_subsequences, whole_scene
    from .format.v1 import PROTECTED_POSE_SETS
    from .model import PoseSet
    from .plugin_api import OptimizerResult
    from .plugins import find_plugin
    from .progress import NullProgress

    progress = progress or NullProgress()
    out_name = out_poses or method
    if not POSE_SET_NAME.match(out_name):
        raise InvalidArgumentError(f"{out_name!r} cannot name a pose set (letters, digits, '_', '.', '-')",
                                   "--out-poses")
    optimizer_cls, config = optimizer_config(method, config_file, overrides, device, stage, warn)
    info = find_plugin("optimizer", method)

    scene = open_scene(scene_path)
    if out_name in PROTECTED_POSE_SETS:
        raise DriveposeError(f"pose set {out_name!r} is protected", str(scene.path), "choose another --out-poses")
    if out_name in scene.pose_sets() and not overwrite:
        raise DriveposeError(f"pose set {out_name!r} exists", str(scene.path / "pose_sets" / out_name),
                             "choose another --out-poses or pass --overwrite")
    if out_name == init:
        raise InvalidArgumentError("the output pose set cannot be the init pose set", "--out-poses")
    init_ps = scene.pose_set(init)
    subs = select_subsequences(scene, subsequences) or [whole_scene(scene)]

    run_dir = scene.path / "runs" / out_name
    cfg = config_to_dict(config)
    identity = {"method": method, "init": init, "subsequences": [s.id for s in subs],
                "config": {k: v for k, v in cfg.items() if k not in RESUME_INDEPENDENT}}
    check_run_dir(run_dir, identity, overwrite, defaults=_default_config(optimizer_cls))
    run_dir.mkdir(parents=True, exist_ok=True)
    extra = {"kind": "optimizer", "method": method, "plugin_target": info.target,
             "plugin_distribution": info.distribution, "plugin_version": info.version, "scene": str(scene.path),
             "out_poses": out_name, "config_hash": config_hash(config),
             "run": {k: v for k, v in identity.items() if k != "config"}}
    save_config(config, run_dir / "config.yaml", extra=extra)

    optimizer = optimizer_cls(config)
    started = time.perf_counter()
    result = optimizer.run(scene, init_ps, subs, run_dir, progress)
    seconds = time.perf_counter() - started
    if not isinstance(result, OptimizerResult) or not isinstance(result.pose_set, PoseSet):
        got = type(result.pose_set if isinstance(result, OptimizerResult) else result).__name__
        raise PluginError(f"optimizer {method!r} returned a {got}, not an OptimizerResult with a PoseSet",
                          info.target, "return drivepose.plugin_api.OptimizerResult(pose_set, record)")
    check_poses(result.pose_set, method)
    original_t = scene.pose_set("original").trajectory.timestamps_ns
    traj = result.pose_set.trajectory
    if traj.start_ns > original_t[0] or traj.end_ns < original_t[-1]:
        raise PluginError(f"optimizer {method!r} returned a trajectory ({traj.start_ns}..{traj.end_ns} ns) that does "
                          f"not cover the scene ({original_t[0]}..{original_t[-1]} ns)", info.target,
                          "return poses at every original timestamp")
    changes = pose_changes(init_ps, result.pose_set)
    provenance = {"method": method, "init": init, "subsequences": [s.id for s in subs],
                  "config_hash": config_hash(config), "run_dir": str(Path("runs") / out_name)}
    out_ps = result.pose_set.copy(name=out_name, **provenance)

    record = {"method": method, "scene": str(scene.path), "init": init, "out_poses": out_name,
              "subsequences": [s.id for s in subs], "config_hash": config_hash(config), "config": cfg,
              "wall_time_s": round(seconds, 3), "drivepose_version": __version__, "git_commit": git_commit(),
              "plugin": {"target": info.target, "distribution": info.distribution, "version": info.version},
              "changes": changes, "record": jsonable(result.record)}
    # The record first: a run killed in between has no pose set, so a plain rerun redoes it and writes both.
    write_text(run_dir / "record.json", json.dumps(record, indent=2, allow_nan=False) + "\n")
    path = scene.write_pose_set(out_ps, overwrite=overwrite)
    return {"pose_set": out_name, "path": str(path), "method": method, "init": init,
            "subsequences": [s.id for s in subs], "wall_time_s": round(seconds, 3),
            "config": str(run_dir / "config.yaml"), "record": str(run_dir / "record.json"), "changes": changes,
            "config_hash": config_hash(config)}


__all__ = ["run_optimizer", "optimizer_config", "InvalidArgumentError", "check_poses", "pose_changes",
           "check_run_dir", "POSE_SET_NAME"]
