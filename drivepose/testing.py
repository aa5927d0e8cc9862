"""Conformance kit: test a plugin the way drivepose tests its built-ins.

```python
# tests/test_my_plugin.py of a third-party package
from drivepose.testing import check_metric, check_optimizer, check_registered, minimal_scene

def test_optimizer(tmp_path):
    scene = minimal_scene(tmp_path / "scene")          # hand-made, no optional dependencies, milliseconds
    check_registered("optimizer", "my_optimizer", MyOptimizer)
    check_optimizer(MyOptimizer, scene, overrides=["iterations=5"], max_seconds=60)

def test_metric(tmp_path):
    check_metric(MyMetric, minimal_scene(tmp_path / "scene"))
```
`tiny_scene(path)` builds drivepose's `tiny` synthetic scene instead (images rendered from a 3D world, exact
ground truth; needs `pip install 'drivepose[synthetic]'`).

Every check raises `AssertionError` with a message saying what is wrong and returns what it produced (the config,
the `OptimizerResult`, the `MetricValue`) for further checks of your own.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .hashing import tree_hash

__all__ = ["check_config", "check_registered", "check_adapter", "check_optimizer", "check_metric", "minimal_scene",
           "tiny_scene"]

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _fail(message: str) -> AssertionError:
    return AssertionError(message)


def _label(cls: Any) -> str:
    return f"{getattr(cls, '__module__', '?')}.{getattr(cls, '__qualname__', cls)}"


def _check_attributes(cls: Any, kind: str) -> None:
    from .plugins import REQUIRED_ATTRIBUTES

    if not isinstance(cls, type):
        raise _fail(f"{cls!r} is not a class: a {kind} plugin is a class constructed as Plugin(config)")
    missing = [a for a in REQUIRED_ATTRIBUTES[kind] if not hasattr(cls, a)]
    if missing:
        raise _fail(f"{_label(cls)} lacks {', '.join(missing)} (required by the {kind} protocol, see "
                    f"drivepose.plugin_api)")
    name = cls.name
    if not isinstance(name, str) or not _NAME.match(name):
        raise _fail(f"{_label(cls)}.name must be a non-empty str of letters, digits, '_', '.', '-', got {name!r}")
    requires = getattr(cls, "requires", {})
    if not isinstance(requires, dict) or not all(isinstance(k, str) for k in requires):
        raise _fail(f"{_label(cls)}.requires must map import names to extras, e.g. {{'torch': 'nerf'}}, "
                    f"got {requires!r}")
    for method in {"adapter": ("scenes", "convert"), "optimizer": ("run",), "metric": ("evaluate",)}[kind]:
        if not callable(getattr(cls, method)):
            raise _fail(f"{_label(cls)}.{method} is not callable")
    if kind == "metric":
        if not isinstance(cls.unit, str):
            raise _fail(f"{_label(cls)}.unit must be a str (e.g. 'px', 'dB', '' for unitless), got {cls.unit!r}")
        if not isinstance(cls.higher_is_better, bool):
            raise _fail(f"{_label(cls)}.higher_is_better must be a bool, got {cls.higher_is_better!r}")
        needs = cls.needs
        if not isinstance(needs, tuple) or not all(n in ("camera", "lidar") for n in needs):
            raise _fail(f"{_label(cls)}.needs must be a tuple of 'camera'/'lidar', got {needs!r}")


def check_config(config_cls: Any) -> Any:
    """Config is a dataclass constructible with defaults whose values round-trip through YAML; returns `Config()`."""
    import yaml

    from .config import build_config, config_to_dict, load_config, save_config

    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise _fail(f"Config {config_cls!r} is not a dataclass (decorate it with @dataclass)")
    try:
        config = config_cls()
    except TypeError as e:
        raise _fail(f"{_label(config_cls)}() fails ({e}): every Config field needs a default") from None
    d = config_to_dict(config)
    try:
        text = yaml.safe_dump(d)
    except yaml.YAMLError as e:
        raise _fail(f"config_to_dict({_label(config_cls)}()) is not plain YAML: {e}") from None
    try:
        again = build_config(config_cls, yaml.safe_load(text))
    except Exception as e:  # noqa: BLE001
        raise _fail(f"{_label(config_cls)} does not load back from its own YAML: {e}") from None
    if config_to_dict(again) != d:
        raise _fail(f"{_label(config_cls)} changes through YAML: {d} -> {config_to_dict(again)}")
    with tempfile.TemporaryDirectory() as tmp:
        path = save_config(config, Path(tmp) / "config.yaml", extra={"check": "round-trip"})
        loaded = load_config(config_cls, path, [])
        if config_to_dict(loaded) != d:
            raise _fail(f"{_label(config_cls)} changes through save_config/load_config: {d} -> "
                        f"{config_to_dict(loaded)}")
    return config


def check_registered(kind: str, name: str, cls: type | None = None) -> type:
    """(kind, name) is discoverable through entry points (or DRIVEPOSE_PLUGINS), loads, and is `cls` if given."""
    from .errors import PluginError
    from .plugins import list_plugins, load_plugin

    names = [p.name for p in list_plugins(kind)]
    if name not in names:
        raise _fail(f"{kind} {name!r} is not registered (found {names}); declare it under "
                    f"[project.entry-points.\"drivepose.{kind}s\"] and reinstall the package")
    try:
        loaded = load_plugin(kind, name)
    except PluginError as e:
        raise _fail(f"{kind} {name!r} does not load: {e}") from None
    if cls is not None and loaded is not cls:
        raise _fail(f"{kind} {name!r} loads {_label(loaded)}, expected {_label(cls)}")
    if getattr(loaded, "name", None) != name:
        raise _fail(f"{kind} {name!r}: the class says name = {getattr(loaded, 'name', None)!r}; make the entry-point "
                    f"name and the class's name equal")
    return loaded


def _make_config(cls: type, config: Any, overrides: Iterable[str]) -> Any:
    from .config import build_config

    if config is not None:
        return config
    return build_config(cls.Config, {}, list(overrides))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON-serializable")


def _check_json(obj: Any, what: str) -> None:
    try:
        json.dumps(obj, default=_json_default)
    except (TypeError, ValueError) as e:
        raise _fail(f"{what} is not JSON-serializable: {e}") from None


def check_adapter(cls: type, out: Path | None = None, source: Path | None = None, scene: str | None = None,
                  config: Any = None, overrides: Iterable[str] = ()) -> Any:
    """Protocol attributes and Config; with `out`, converts `scene` (or the first of `scenes(source)`) into
    `out` and checks that it opens as a valid scene with an `original` pose set. Returns the opened scene, or
    the config when `out` is None."""
    from .progress import NullProgress

    _check_attributes(cls, "adapter")
    default = check_config(cls.Config)
    if out is None:
        return default
    adapter = cls(_make_config(cls, config, overrides))
    names = adapter.scenes(source)
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _fail(f"{_label(cls)}.scenes() must return a list of str, got {names!r}")
    if scene is None:
        if not names:
            raise _fail(f"{_label(cls)}.scenes({source}) found no scene")
        scene = names[0]
    path = adapter.convert(source, scene, Path(out), NullProgress())
    from . import open_scene

    try:
        opened = open_scene(path)
    except Exception as e:  # noqa: BLE001
        raise _fail(f"{_label(cls)}.convert wrote {path}, which does not open as a scene: {e}") from None
    if "original" not in opened.pose_sets():
        raise _fail(f"the converted scene {path} has no 'original' pose set")
    if opened.reference_sensor not in opened.sensors:
        raise _fail(f"the converted scene's reference sensor {opened.reference_sensor!r} is not a sensor")
    for sensor in opened.sensors:
        if len(opened.frames(sensor)) == 0:
            raise _fail(f"sensor {sensor!r} of the converted scene has no frames")
    return opened


def _check_pose_set(ps: Any, scene: Any, original: Any, what: str) -> None:
    from .geometry import se3
    from .model import PoseSet

    if not isinstance(ps, PoseSet):
        raise _fail(f"{what}.pose_set is a {type(ps).__name__}, not a drivepose.model.PoseSet")
    if set(ps.extrinsics) != set(scene.sensors):
        raise _fail(f"{what}.pose_set has extrinsics for {sorted(ps.extrinsics)}; the scene's sensors are "
                    f"{sorted(scene.sensors)}")
    arrays = [("extrinsic " + s, T) for s, T in ps.extrinsics.items()]
    arrays += [("trajectory", ps.trajectory.T_world_from_x)]
    arrays += [(f"sensor trajectory {s}", t.T_world_from_x) for s, t in ps.sensor_trajectories.items()]
    for label, T in arrays:
        T = np.asarray(T)
        if not np.isfinite(T).all():
            raise _fail(f"{what}.pose_set: {label} has non-finite values; detect divergence and raise "
                        f"drivepose.errors.OptimizerDivergedError instead")
        if not se3.is_rigid(T.reshape(-1, 4, 4), atol=1e-5).all():
            raise _fail(f"{what}.pose_set: {label} is not a rigid transform (orthonormalize the rotation)")
    t = original.trajectory.timestamps_ns
    if ps.trajectory.start_ns > t[0] or ps.trajectory.end_ns < t[-1]:
        raise _fail(f"{what}.pose_set trajectory spans {ps.trajectory.start_ns}..{ps.trajectory.end_ns} ns; it must "
                    f"cover every original timestamp ({t[0]}..{t[-1]} ns)")
    for sensor, traj in ps.sensor_trajectories.items():
        if sensor not in scene.sensors:
            raise _fail(f"{what}.pose_set has a per-frame trajectory for unknown sensor {sensor!r}")
        ft = scene.frames(sensor).timestamps_ns
        if len(ft) and (traj.start_ns > ft[0] or traj.end_ns < ft[-1]):
            raise _fail(f"{what}.pose_set per-frame trajectory of {sensor!r} does not cover its frames")


def check_optimizer(cls: type, scene_path: Path | str, init: str = "original", max_seconds: float = 120.0,
                    config: Any = None, overrides: Iterable[str] = (), subsequences: Sequence[str] | None = None,
                    workdir: Path | None = None) -> Any:
    """Run the optimizer on the scene and check its `OptimizerResult`; returns it.

    Checks: protocol attributes; Config round-trips; `run` returns an `OptimizerResult` whose `PoseSet` has every
    sensor, is finite and rigid, covers every original timestamp; `record` is JSON-serializable; the `init` pose
    set is not modified (in memory or on disk) and no pose set is written by the optimizer; it finishes within
    `max_seconds` (pass a small config through `overrides` to make it fast).
    """
    from . import open_scene
    from .evaluation.runner import select_subsequences, whole_scene
    from .plugin_api import OptimizerResult
    from .progress import NullProgress

    _check_attributes(cls, "optimizer")
    check_config(cls.Config)
    scene_path = Path(scene_path)
    scene = open_scene(scene_path)
    if init not in scene.pose_sets():
        raise _fail(f"the scene {scene_path} has no pose set {init!r} to start from (has {scene.pose_sets()})")
    before = {name: tree_hash(scene_path / "pose_sets" / name) for name in scene.pose_sets()}
    init_ps = scene.pose_set(init)
    snapshot = init_ps.copy()
    subs = select_subsequences(scene, subsequences or "all") or [whole_scene(scene)]
    optimizer = cls(_make_config(cls, config, overrides))
    with tempfile.TemporaryDirectory() as tmp:
        wd = Path(workdir) if workdir is not None else Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        result = optimizer.run(scene, init_ps, subs, wd, NullProgress())
        seconds = time.perf_counter() - started
    what = f"{_label(cls)}.run()"
    if not isinstance(result, OptimizerResult):
        raise _fail(f"{what} returned a {type(result).__name__}, not a drivepose.plugin_api.OptimizerResult")
    _check_pose_set(result.pose_set, scene, scene.pose_set("original"), what)
    if not isinstance(result.record, dict):
        raise _fail(f"{what}.record must be a dict, got {type(result.record).__name__}")
    _check_json(result.record, f"{what}.record")
    for sensor, T in snapshot.extrinsics.items():
        if not np.array_equal(T, init_ps.extrinsics[sensor]):
            raise _fail(f"{what} modified the init pose set's extrinsic of {sensor!r} in place; work on a copy "
                        f"(init.copy())")
    if not np.array_equal(snapshot.trajectory.T_world_from_x, init_ps.trajectory.T_world_from_x):
        raise _fail(f"{what} modified the init trajectory in place; work on a copy (init.copy())")
    after = {name: tree_hash(scene_path / "pose_sets" / name) for name in open_scene(scene_path).pose_sets()}
    for name, digest in before.items():
        if after.get(name) != digest:
            raise _fail(f"{what} modified pose set {name!r} on disk; an optimizer only returns its poses")
    added = sorted(set(after) - set(before))
    if added:
        raise _fail(f"{what} wrote pose sets {added} itself; return the PoseSet and let drivepose write it")
    if seconds > max_seconds:
        raise _fail(f"{what} took {seconds:.1f} s, more than max_seconds={max_seconds}; pass a smaller config")
    return result


def check_metric(cls: type, scene_path: Path | str, pose_set: str = "ground_truth", config: Any = None,
                 overrides: Iterable[str] = (), subsequence: str | None = None, workdir: Path | None = None) -> Any:
    """Evaluate the metric twice on `pose_set` (falls back to `original` when the default `ground_truth` is absent)
    and check the `MetricValue`; returns it.

    Checks: protocol attributes (`unit` str, `higher_is_better` bool, `needs` tuple); Config round-trips; the value
    is a finite number, or None with a `reason` (raising `MetricUnavailableError` counts as that); `details` is
    JSON-serializable; a second call (with the caches the first one left in `workdir`) gives the same value.
    """
    from . import open_scene
    from .errors import MetricUnavailableError
    from .plugin_api import MetricValue
    from .progress import NullProgress

    _check_attributes(cls, "metric")
    check_config(cls.Config)
    scene = open_scene(scene_path)
    if pose_set not in scene.pose_sets():
        if pose_set == "ground_truth":
            pose_set = "original"
        else:
            raise _fail(f"the scene {scene_path} has no pose set {pose_set!r} (has {scene.pose_sets()})")
    sub = scene.subsequence(subsequence) if subsequence is not None else None
    metric = cls(_make_config(cls, config, overrides))
    what = f"{_label(cls)}.evaluate()"
    values = []
    with tempfile.TemporaryDirectory() as tmp:
        wd = Path(workdir) if workdir is not None else Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        for _ in range(2):  # the second call may read the first one's caches
            try:
                mv = metric.evaluate(scene, scene.pose_set(pose_set), sub, wd, NullProgress())
            except MetricUnavailableError as e:  # a legitimate outcome: drivepose records the reason
                mv = MetricValue(None, cls.unit, reason=e.one_line())
            if not isinstance(mv, MetricValue):
                raise _fail(f"{what} returned a {type(mv).__name__}, not a drivepose.plugin_api.MetricValue")
            if mv.value is None:
                if not (isinstance(mv.reason, str) and mv.reason.strip()):
                    raise _fail(f"{what} returned value=None without a reason; say why it could not run")
            else:
                v = mv.value
                if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                    raise _fail(f"{what} value is a {type(v).__name__}, not a number")
                if not math.isfinite(float(v)):
                    raise _fail(f"{what} value is {v}; return value=None with a reason when it cannot be computed")
            if not isinstance(mv.details, dict):
                raise _fail(f"{what}.details must be a dict, got {type(mv.details).__name__}")
            _check_json(mv.details, f"{what}.details")
            values.append(mv)
    first, second = values
    if (first.value is None) != (second.value is None) or (
            first.value is not None and not math.isclose(float(first.value), float(second.value), rel_tol=1e-9,
                                                         abs_tol=1e-12)):
        raise _fail(f"{what} is not deterministic: {first.value!r} then {second.value!r} on the same input "
                    f"(seed random generators; check the caches in workdir)")
    return first


# --- scenes for tests ---------------------------------------------------------------------------------------
def tiny_scene(path: Path | str, seed: int = 0) -> Path:
    """drivepose's `tiny` synthetic scene at `path` (needs `pip install 'drivepose[synthetic]'`)."""
    from .errors import MissingDependencyError
    from .progress import NullProgress

    try:
        from drivepose_adapters.synthetic import SyntheticAdapter
    except ImportError as e:
        raise MissingDependencyError(f"the synthetic adapter is not available ({e})", "drivepose.testing.tiny_scene",
                                     "pip install 'drivepose[synthetic]', or use minimal_scene()") from None
    return Path(SyntheticAdapter(SyntheticAdapter.Config(preset="tiny", seed=seed)).convert(None, None, Path(path),
                                                                                            NullProgress()))


def minimal_scene(path: Path | str, frames: int = 6, seed: int = 0, width: int = 32, height: int = 24,
                  subsequences: bool = True) -> Path:
    """A small hand-made scene (no optional dependencies, milliseconds): one camera `cam_front` (noise images),
    one LiDAR `lidar_top` (reference sensor; ground-plane points), `frames` synchronised frames at 10 Hz along a
    gentle curve at 5 m/s, pose sets `ground_truth` and `original` (camera extrinsic off by 0.5° / 2 cm, trajectory
    jittered by ~1 cm), and two overlapping subsequences `0000` and `0001` (unless `subsequences=False`)."""
    from .format import SceneWriter
    from .geometry import se3
    from .model import PoseSet, Sensor, Subsequence, Trajectory

    if frames < 2:
        raise ValueError("a scene needs at least 2 frames")
    rng = np.random.default_rng(seed)
    t = (1_000_000_000 + np.arange(frames) * 100_000_000).astype(np.int64)
    s = np.arange(frames) * 0.5  # metres along the path
    yaw = 0.02 * s
    R = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) for a in yaw])
    xyz = np.stack([np.cumsum(np.r_[0, np.cos(yaw[:-1]) * 0.5]), np.cumsum(np.r_[0, np.sin(yaw[:-1]) * 0.5]),
                    np.zeros(frames)], axis=1)
    T_world_from_rig = se3.make(R, xyz)
    R_rig_from_cam = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # OpenCV camera looking along rig x
    extrinsics = {"cam_front": se3.make(R_rig_from_cam, [1.5, 0.0, 1.5]), "lidar_top": se3.make(np.eye(3), [0, 0, 1.8])}
    gt = PoseSet("ground_truth", "lidar_top", {k: v.copy() for k, v in extrinsics.items()},
                 Trajectory(t, T_world_from_rig), metadata={"method": "ground truth"})
    jitter = np.stack([se3.from_rotvec_translation(rng.normal(0, 1e-4, 3), rng.normal(0, 0.01, 3))
                       for _ in range(frames)])
    original_extrinsics = {k: v.copy() for k, v in extrinsics.items()}
    original_extrinsics["cam_front"] = original_extrinsics["cam_front"] @ se3.random_perturbation(rng, 0.5, 0.02)
    original = PoseSet("original", "lidar_top", original_extrinsics, Trajectory(t, T_world_from_rig @ jitter),
                       metadata={"method": "original"})
    K = np.array([[30.0, 0, width / 2], [0, 30.0, height / 2], [0, 0, 1]])
    camera = Sensor("cam_front", "camera", width, height, K)
    lidar = Sensor("lidar_top", "lidar")
    distance = np.r_[0, np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))]
    with SceneWriter(Path(path), name=Path(path).name, reference_sensor="lidar_top",
                     source={"adapter": "minimal", "seed": seed}) as w:
        w.add_sensor(lidar, t)
        w.add_sensor(camera, t)
        for i in range(frames):
            w.write_image("cam_front", i, rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
            pts = np.c_[rng.uniform(-20, 20, (256, 2)), np.full(256, -1.8)]
            w.write_points("lidar_top", i, pts.astype(np.float32))
        w.add_pose_set(original)
        w.add_pose_set(gt)
        if subsequences and frames >= 4:
            half = frames // 2
            pieces = [(0, half), (half - 1, frames - 1)]
            w.set_subsequences([Subsequence(f"{k:04d}", int(t[a]), int(t[b]), float(distance[b] - distance[a]), a, b)
                                for k, (a, b) in enumerate(pieces)])
    return Path(path)
