"""`drivepose optimize SCENE --method NAME [--init original] [--subsequences all|ID,...] [--config FILE]
[--set k=v ...] [--out-poses NAME] [--overwrite] [--device auto|cpu|cuda] [--stage STAGE] [--json]`.

Runs an optimizer plugin and writes its poses as a new pose set (default name: the method name). The run folder
`SCENE/runs/<out-poses>/` holds the optimizer's checkpoints (a rerun with the same settings resumes), the config
(`config.yaml`, reusable with `--config`) and `record.json` (the optimizer's record, wall time, versions).
`--overwrite` replaces an existing pose set of that name and starts the run from scratch.
"""
from __future__ import annotations

import re
import shutil
import time
from pathlib import Path
from typing import Any

import click

from .common import emit_json, progress

_POSE_SET_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
# Config keys that do not change what a checkpoint means (a run may resume on another device).
_RESUME_INDEPENDENT = ("device",)


def _config_fields(config_cls: type) -> set[str]:
    import dataclasses

    return {f.name for f in dataclasses.fields(config_cls)}


def _check_run_dir(run_dir: Path, identity: dict[str, Any], overwrite: bool) -> None:
    """Refuse to resume checkpoints that belong to a different run; `--overwrite` starts afresh."""
    import yaml

    from drivepose.errors import DriveposeError

    if not run_dir.exists():
        return
    if overwrite:
        shutil.rmtree(run_dir)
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
        before["config"] = {k: v for k, v in before["config"].items() if k not in _RESUME_INDEPENDENT}
    if before != identity:
        changed = sorted(k for k in identity if before.get(k) != identity[k])
        raise DriveposeError(f"the run folder holds checkpoints of a run with different {', '.join(changed)}",
                             str(run_dir), "pass --overwrite to start afresh, or choose another --out-poses")


def _changes(init: Any, result: Any) -> dict[str, Any]:
    """How far the result moved from the init: per-sensor extrinsic and mean trajectory change."""
    import numpy as np

    from drivepose.geometry import se3

    out: dict[str, Any] = {"extrinsics": {}}
    for sensor in sorted(result.extrinsics):
        rot, trans = se3.relative_error(result.extrinsics[sensor], init.extrinsics[sensor])
        out["extrinsics"][sensor] = {"rotation_deg": float(rot), "translation_m": float(trans)}
    t = init.trajectory.timestamps_ns
    rot, trans = se3.relative_error(result.T_world_from_rig(t, outside="clamp"), init.trajectory.T_world_from_x)
    out["trajectory"] = {"mean_rotation_deg": float(np.mean(rot)), "mean_translation_m": float(np.mean(trans)),
                         "max_translation_m": float(np.max(trans))}
    return out


def _check_poses(pose_set: Any, method: str) -> None:
    """Finite (else `OptimizerDivergedError`) and rigid (else `PluginError`), before anything is written."""
    import numpy as np

    from drivepose.errors import OptimizerDivergedError, PluginError
    from drivepose.geometry import se3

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


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(path_type=Path))
@click.option("--method", required=True, help="Optimizer plugin (see `drivepose plugins list --kind optimizer`).")
@click.option("--init", "init", default="original", show_default=True, help="Pose set to start from.")
@click.option("--subsequences", default="all", show_default=True, help="'all' or comma-separated subsequence ids.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML file with optimizer options.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override one optimizer option.")
@click.option("--out-poses", default=None, help="Name of the pose set to write [default: the method name].")
@click.option("--overwrite", is_flag=True, help="Replace an existing pose set of that name (restarts the run).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help="Device for optimizers with a `device` option [default: the optimizer's].")
@click.option("--stage", default=None, help="Stage for optimizers with a `stage` option (same as --set stage=...).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def optimize(scene_path: Path, method: str, init: str, subsequences: str, config_file: Path | None,
             overrides: tuple[str, ...], out_poses: str | None, overwrite: bool, device: str | None,
             stage: str | None, as_json: bool) -> None:
    """Refine the poses of SCENE with optimizer --method and write them as a new pose set."""
    from drivepose import __version__, open_scene
    from drivepose.atomic import write_text
    from drivepose.config import config_hash, config_to_dict, git_commit, load_config, save_config
    from drivepose.errors import DriveposeError, PluginError
    from drivepose.evaluation.runner import select_subsequences, whole_scene
    from drivepose.format.v1 import PROTECTED_POSE_SETS
    from drivepose.model import PoseSet
    from drivepose.plugin_api import OptimizerResult
    from drivepose.plugins import find_plugin, load_plugin

    out_name = out_poses or method
    if not _POSE_SET_NAME.match(out_name):
        raise click.BadParameter(f"{out_name!r} cannot name a pose set (letters, digits, '_', '.', '-')",
                                 param_hint="--out-poses")
    optimizer_cls = load_plugin("optimizer", method)
    info = find_plugin("optimizer", method)
    fields = _config_fields(optimizer_cls.Config)
    implied = []
    if device is not None:
        if "device" in fields:
            implied.append(f"device={device}")
        else:
            click.echo(f"warning: optimizer {method!r} has no device option; --device {device} is ignored", err=True)
    if stage is not None:
        if "stage" not in fields:
            raise click.BadParameter(f"optimizer {method!r} has no stage option", param_hint="--stage")
        implied.append(f"stage={stage}")
    config = load_config(optimizer_cls.Config, config_file, implied + list(overrides))

    scene = open_scene(scene_path)
    if out_name in PROTECTED_POSE_SETS:
        raise DriveposeError(f"pose set {out_name!r} is protected", str(scene.path), "choose another --out-poses")
    if out_name in scene.pose_sets() and not overwrite:
        raise DriveposeError(f"pose set {out_name!r} exists", str(scene.path / "pose_sets" / out_name),
                             "choose another --out-poses or pass --overwrite")
    if out_name == init:
        raise click.BadParameter("the output pose set cannot be the init pose set", param_hint="--out-poses")
    init_ps = scene.pose_set(init)
    subs = select_subsequences(scene, subsequences) or [whole_scene(scene)]

    run_dir = scene.path / "runs" / out_name
    cfg = config_to_dict(config)
    identity = {"method": method, "init": init, "subsequences": [s.id for s in subs],
                "config": {k: v for k, v in cfg.items() if k not in _RESUME_INDEPENDENT}}
    _check_run_dir(run_dir, identity, overwrite)
    run_dir.mkdir(parents=True, exist_ok=True)
    extra = {"kind": "optimizer", "method": method, "plugin_target": info.target,
             "plugin_distribution": info.distribution, "plugin_version": info.version, "scene": str(scene.path),
             "out_poses": out_name, "config_hash": config_hash(config),
             "run": {k: v for k, v in identity.items() if k != "config"}}
    save_config(config, run_dir / "config.yaml", extra=extra)

    optimizer = optimizer_cls(config)
    started = time.perf_counter()
    result = optimizer.run(scene, init_ps, subs, run_dir, progress(as_json))
    seconds = time.perf_counter() - started
    if not isinstance(result, OptimizerResult) or not isinstance(result.pose_set, PoseSet):
        got = type(result.pose_set if isinstance(result, OptimizerResult) else result).__name__
        raise PluginError(f"optimizer {method!r} returned a {got}, not an OptimizerResult with a PoseSet",
                          info.target, "return drivepose.plugin_api.OptimizerResult(pose_set, record)")
    _check_poses(result.pose_set, method)
    original_t = scene.pose_set("original").trajectory.timestamps_ns
    traj = result.pose_set.trajectory
    if traj.start_ns > original_t[0] or traj.end_ns < original_t[-1]:
        raise PluginError(f"optimizer {method!r} returned a trajectory ({traj.start_ns}..{traj.end_ns} ns) that does "
                          f"not cover the scene ({original_t[0]}..{original_t[-1]} ns)", info.target,
                          "return poses at every original timestamp")
    changes = _changes(init_ps, result.pose_set)
    provenance = {"method": method, "init": init, "subsequences": [s.id for s in subs], "config_hash": config_hash(config),
                  "run_dir": str(Path("runs") / out_name)}
    out_ps = result.pose_set.copy(name=out_name, **provenance)
    path = scene.write_pose_set(out_ps, overwrite=overwrite)

    from drivepose.evaluation.runner import jsonable

    record = {"method": method, "scene": str(scene.path), "init": init, "out_poses": out_name,
              "subsequences": [s.id for s in subs], "config_hash": config_hash(config), "config": cfg,
              "wall_time_s": round(seconds, 3), "drivepose_version": __version__, "git_commit": git_commit(),
              "plugin": {"target": info.target, "distribution": info.distribution, "version": info.version},
              "changes": changes, "record": jsonable(result.record)}
    import json

    write_text(run_dir / "record.json", json.dumps(record, indent=2, allow_nan=False) + "\n")
    summary = {"pose_set": out_name, "path": str(path), "method": method, "init": init,
               "subsequences": [s.id for s in subs], "wall_time_s": round(seconds, 3),
               "config": str(run_dir / "config.yaml"), "record": str(run_dir / "record.json"), "changes": changes}
    if as_json:
        emit_json(summary)
        return
    click.echo(f"wrote pose set {out_name!r} ({path}) with {method} from {init!r} in {seconds:.1f} s")
    for sensor, c in changes["extrinsics"].items():
        click.echo(f"  extrinsic {sensor}: moved {c['rotation_deg']:.3f} deg, {100 * c['translation_m']:.2f} cm")
    tr = changes["trajectory"]
    click.echo(f"  trajectory: moved {100 * tr['mean_translation_m']:.2f} cm on average "
               f"(max {100 * tr['max_translation_m']:.2f} cm), {tr['mean_rotation_deg']:.3f} deg")
    click.echo(f"  config and record: {run_dir}")
