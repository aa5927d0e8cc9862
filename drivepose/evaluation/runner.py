"""Run metric plugins over (subsequence × pose set) of a scene, with cached, resumable results.

```python
from drivepose.evaluation.runner import prepare_metrics, run_evaluation

metrics = prepare_metrics("all", config_file=None, overrides=["mean_rig_speed.window=3"])
evaluation = run_evaluation(scene, ["original", "moisst"], metrics, subsequences="all", progress=progress)
evaluation.value("0000", "moisst", "reprojection")
```

Layout inside the scene's store: the scene directory, or `<cache dir>/<scene name>-<scene id>/` with a cache
folder (`cache_dir=`, `--cache-dir`, `DRIVEPOSE_CACHE_DIR`; `drivepose.evaluation.store`):
```
cache/metrics/<metric>/                                  the metric's pose-independent caches (its `workdir`)
results/<metric>/<subsequence>/<pose_set>-<confighash>.json  one result, written atomically
```
A result is reused when its config hash, the pose set's *content* hash and the subsequence's bounds match, so a
rerun skips finished work, an interrupted run resumes, and a re-optimized pose set of the same name is rescored.
`<subsequence>` is `all` when the scene has no subsequences (the metric then gets `subsequence=None`).
A metric that raises `MetricUnavailableError` or returns `value=None` records its reason; so does one whose
optional dependency is missing (that one is not cached: installing the dependency fixes it).
"""
from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..errors import ConfigError, DriveposeError, MetricUnavailableError, MissingDependencyError, PluginError
from ..hashing import content_hash
from ..model import PoseSet, Subsequence
from ..plugin_api import MetricValue
from ..progress import NullProgress, Progress
from .store import is_read_only_error, read_only_error, scene_store

WHOLE_SCENE = "all"
RESULT_FORMAT = 1
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


# --- selections --------------------------------------------------------------------------------------------
def _split(spec: str | Sequence[str] | None) -> list[str] | None:
    """None for 'all' (or None), else the list of names (comma-separated string or sequence)."""
    if spec is None:
        return None
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s).strip() for s in spec]
    items = [s for s in items if s]
    if not items or items == [WHOLE_SCENE]:
        return None
    return list(dict.fromkeys(items))


def whole_scene(scene: Any) -> Subsequence:
    """A subsequence covering the scene's whole `original` reference trajectory (id 'all')."""
    traj = scene.pose_set("original").trajectory
    return Subsequence(WHOLE_SCENE, traj.start_ns, traj.end_ns, float(traj.travelled_distance()[-1]), 0,
                       len(traj) - 1)


def select_subsequences(scene: Any, spec: str | Sequence[str] | None = "all") -> list[Subsequence]:
    """The scene's subsequences named by `spec` ('all' or ids, comma-separated); [] when the scene has none."""
    available = scene.subsequences()
    ids = _split(spec)
    if ids is None:
        return available
    by_id = {s.id: s for s in available}
    unknown = [i for i in ids if i not in by_id]
    if unknown:
        listing = ", ".join(by_id) if by_id else "none (the scene is one piece; use --subsequences all)"
        raise DriveposeError(f"scene has no subsequence {unknown[0]!r}", str(scene.path),
                             f"use all or one of: {listing}")
    return [by_id[i] for i in ids]


def select_pose_sets(scene: Any, spec: str | Sequence[str] | None) -> list[str]:
    """Pose set names named by `spec` ('all' or names, comma-separated), checked against the scene."""
    available = scene.pose_sets()
    names = _split(spec)
    if names is None:
        return available
    for n in names:
        if n not in available:
            import difflib

            close = difflib.get_close_matches(n, available, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise DriveposeError(f"scene has no pose set {n!r}", str(scene.path), f"{hint}use one of {available}")
    return names


def pose_set_hash(pose_set: PoseSet) -> str:
    """A hash of a pose set's content (extrinsics, trajectory, per-sensor trajectories), not of its name."""
    return content_hash(pose_set)


# --- metrics and their configs -----------------------------------------------------------------------------
@dataclass
class PreparedMetric:
    """A metric plugin ready to run, or the reason it cannot (missing optional dependency)."""

    name: str
    cls: type | None
    config: Any
    config_hash: str
    unit: str = ""
    higher_is_better: bool = True
    needs: tuple[str, ...] = ()
    distribution: str | None = None
    version: str | None = None
    unavailable: str | None = None  # why it cannot run here
    _instance: Any = field(default=None, repr=False)

    @property
    def instance(self) -> Any:
        if self._instance is None:
            self._instance = self.cls(self.config)
        return self._instance

    def describe(self) -> dict[str, Any]:
        return {"unit": self.unit, "higher_is_better": self.higher_is_better, "config_hash": self.config_hash,
                "distribution": self.distribution, "version": self.version, "unavailable": self.unavailable}


def _split_metric_config(names: list[str], data: dict, overrides: Iterable[str], known: list[str],
                         source: Path | None) -> tuple[dict[str, dict], dict[str, list[str]]]:
    import difflib

    from ..config import override_prefix_fix

    per_file: dict[str, dict] = {}
    for key, value in (data or {}).items():
        key = str(key)
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ConfigError(f"config key {key!r} is not a metric", str(source) if source else "config",
                              f"{hint}the file maps metric names to their options; metrics: {', '.join(known)}")
        if not isinstance(value, dict) and value is not None:
            raise ConfigError(f"options of metric {key!r} must be a mapping", f"{source}: {key}" if source else key)
        per_file[key] = value or {}
    per_set: dict[str, list[str]] = {n: [] for n in names}
    for text in overrides:
        key = text.split("=", 1)[0].strip()
        metric, _, rest = key.partition(".")
        if "=" not in text or not rest:
            raise ConfigError(f"override {text!r} is not METRIC.KEY=VALUE", f"--set {text}",
                              override_prefix_fix(text, "metric", names))
        if metric not in names:
            close = difflib.get_close_matches(metric, names, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ConfigError(f"override names metric {metric!r}, which is not being evaluated", f"--set {text}",
                              f"{hint}evaluated metrics: {', '.join(names)}")
        per_set[metric].append(text.split(".", 1)[1])
    return per_file, per_set


def prepare_metrics(spec: str | Sequence[str] | None = "all", config_file: Path | None = None,
                    overrides: Iterable[str] = ()) -> list[PreparedMetric]:
    """Load the metric plugins named by `spec` ('all' or names) with their configs.

    `config_file` is YAML mapping metric name -> options; `overrides` are `metric.key=value`.
    An unknown name or a broken plugin raises `PluginError`; a missing optional dependency is recorded.
    """
    from ..config import build_config, config_hash, read_config_file, result_config_dict
    from ..plugins import check_requirements, find_plugin, load_plugin, plugin_names

    known = plugin_names("metric")
    names = _split(spec)
    if names is None:
        names = known
        if not names:
            raise PluginError("no metric plugins are installed", "entry-point group drivepose.metrics",
                              "install drivepose's metrics (pip install 'drivepose[colmap]') or a metric package")
    infos = {n: find_plugin("metric", n) for n in names}  # raises for unknown names and conflicts
    for n in names:
        if not _SAFE_NAME.match(n):
            raise PluginError(f"metric name {n!r} cannot name a results folder", infos[n].target,
                              "rename the entry point (letters, digits, _ . -)")
    data = read_config_file(config_file) if config_file is not None else {}
    per_file, per_set = _split_metric_config(names, data, overrides, known, config_file)
    prepared = []
    for n in names:
        info = infos[n]
        try:
            cls = load_plugin("metric", n, requirements=False)
        except MissingDependencyError as e:  # imported a missing package at module level
            prepared.append(PreparedMetric(n, None, None, "", distribution=info.distribution, version=info.version,
                                           unavailable=e.one_line()))
            continue
        config = build_config(cls.Config, per_file.get(n, {}), per_set.get(n, []), config_file, key_prefix=n)
        # the result's key: options that only change how it is computed (threads, logging) are left out
        cfg_hash = config_hash({"metric": n, "config": result_config_dict(config)})
        pm = PreparedMetric(n, cls, config, cfg_hash, str(cls.unit), bool(cls.higher_is_better),
                            tuple(getattr(cls, "needs", ()) or ()), info.distribution, info.version)
        try:
            check_requirements(info, cls)
        except MissingDependencyError as e:
            pm.unavailable = e.one_line()
        prepared.append(pm)
    return prepared


# --- results -----------------------------------------------------------------------------------------------
@dataclass
class EvaluationResult:
    scene: str
    subsequence: str  # 'all' for the whole scene
    pose_set: str
    metric: str
    value: float | None
    unit: str
    higher_is_better: bool
    reason: str | None = None
    details: dict[str, Any] = field(default_factory=dict)
    cached: bool = False
    path: Path | None = None  # where it is stored (None when not stored)
    wall_time_s: float = 0.0

    @property
    def available(self) -> bool:
        return self.value is not None

    def to_dict(self) -> dict[str, Any]:
        return {"subsequence": self.subsequence, "pose_set": self.pose_set, "metric": self.metric,
                "value": self.value, "unit": self.unit, "higher_is_better": self.higher_is_better,
                "reason": self.reason, "details": self.details, "cached": self.cached,
                "path": str(self.path) if self.path else None, "wall_time_s": round(self.wall_time_s, 4)}


@dataclass
class Evaluation:
    scene: str
    scene_path: Path
    subsequences: list[str]
    pose_sets: list[str]
    metrics: dict[str, dict[str, Any]]  # name -> unit, higher_is_better, config_hash ...
    results: list[EvaluationResult]
    store: Path | None = None  # the folder holding cache/ and results/ (the scene, or one in the cache folder)

    def value(self, subsequence: str, pose_set: str, metric: str) -> float | None:
        return self.result(subsequence, pose_set, metric).value

    def result(self, subsequence: str, pose_set: str, metric: str) -> EvaluationResult:
        for r in self.results:
            if (r.subsequence, r.pose_set, r.metric) == (subsequence, pose_set, metric):
                return r
        raise KeyError((subsequence, pose_set, metric))

    @property
    def computed(self) -> int:
        return sum(1 for r in self.results if not r.cached)

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene, "scene_path": str(self.scene_path), "subsequences": self.subsequences,
                "pose_sets": self.pose_sets, "metrics": self.metrics,
                "store": str(self.store) if self.store else None, "results": [r.to_dict() for r in self.results]}


def result_path(store: Path, metric: str, subsequence: str, pose_set: str, cfg_hash: str) -> Path:
    """Where one result is stored in a scene's store (`scene_store`: the scene folder by default)."""
    return Path(store) / "results" / metric / subsequence / f"{pose_set}-{cfg_hash}.json"


def metric_workdir(store: Path, metric: str) -> Path:
    """A metric's `workdir` in a scene's store; the built-in metrics keep their shared caches beside it."""
    return Path(store) / "cache" / "metrics" / metric


def jsonable(x: Any) -> Any:
    """JSON-ready: numpy -> python, non-finite floats -> None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (bool, int, str)) or x is None:
        return x
    if isinstance(x, Path):
        return str(x)
    return str(x)


def _read_cached(path: Path, key: dict[str, Any]) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(data, dict) or data.get("format") != RESULT_FORMAT:
        return None
    if any(data.get(k) != v for k, v in key.items()):
        return None
    return data


def _validate(metric: str, value: Any) -> MetricValue:
    if not isinstance(value, MetricValue):
        raise PluginError(f"metric {metric!r} returned {type(value).__name__}, not a MetricValue",
                          f"metric {metric}", "return drivepose.plugin_api.MetricValue(...)")
    if value.value is not None:
        v = value.value
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise PluginError(f"metric {metric!r} returned a {type(v).__name__} value, not a number",
                              f"metric {metric}", "return a float, or value=None with a reason")
        if not math.isfinite(float(v)):
            raise PluginError(f"metric {metric!r} returned a non-finite value ({v})", f"metric {metric}",
                              "return value=None with a reason when the metric cannot be computed")
    return value


def _missing_sensors(scene: Any, needs: Sequence[str]) -> str | None:
    kinds = {s.kind for s in scene.sensors.values()}
    missing = [k for k in needs if k not in kinds]
    if missing:
        return f"needs a {' and a '.join(missing)} sensor; the scene has {', '.join(sorted(kinds)) or 'none'}"
    return None


def run_evaluation(scene: Any, pose_sets: str | Sequence[str] | None, metrics: Sequence[PreparedMetric],
                   subsequences: str | Sequence[str] | None = "all", progress: Progress | None = None,
                   force: bool = False, pose_set_hashes: dict[str, str] | None = None,
                   cache_dir: Path | str | None = None) -> Evaluation:
    """Score every (subsequence, pose set) with every metric; reuse stored results unless `force`.

    Results are written as soon as they are computed, so an interrupted evaluation resumes on rerun.
    `pose_set_hashes`: content hashes the caller planned with (the bench); a pose set whose content differs now
    is an error, so one run never stores results of one pose set under two keys.
    `cache_dir`: keep caches and results in `<cache_dir>/<scene id>/` (default: `$DRIVEPOSE_CACHE_DIR`, else the
    scene folder); the scene is then only read.
    """
    progress = progress or NullProgress()
    store = scene_store(scene.path, cache_dir)
    names = select_pose_sets(scene, pose_sets)
    subs: list[Subsequence | None] = list(select_subsequences(scene, subsequences)) or [None]
    sub_ids = [s.id if s is not None else WHOLE_SCENE for s in subs]
    hashes = {n: pose_set_hash(scene.pose_set(n)) for n in names}
    for n, expected in (pose_set_hashes or {}).items():
        if n in hashes and hashes[n] != expected:
            raise DriveposeError(f"pose set {n!r} changed during the run (content hash {hashes[n]}, planned with "
                                 f"{expected})", str(Path(scene.path) / "pose_sets" / n),
                                 "rerun: the bench plans every job's cache key once, when it starts")
    results: list[EvaluationResult] = []
    total = len(metrics) * len(subs) * len(names)
    done = 0
    for pm in metrics:
        blocked = pm.unavailable or _missing_sensors(scene, pm.needs)
        for sub, sub_id in zip(subs, sub_ids):
            for pose_name in names:
                done += 1
                base = dict(scene=scene.name, subsequence=sub_id, pose_set=pose_name, metric=pm.name, unit=pm.unit,
                            higher_is_better=pm.higher_is_better)
                if pm.unavailable:  # environment problem: record, do not store
                    results.append(EvaluationResult(**base, value=None, reason=pm.unavailable))
                    continue
                path = result_path(store, pm.name, sub_id, pose_name, pm.config_hash)
                key = {"scene": scene.name, "metric": pm.name, "config_hash": pm.config_hash, "pose_set": pose_name,
                       "pose_set_hash": hashes[pose_name], "subsequence": sub_id,
                       "subsequence_bounds_ns": [sub.start_ns, sub.end_ns] if sub is not None else None}
                cached = None if force else _read_cached(path, key)
                if cached is not None:
                    results.append(EvaluationResult(**base, value=cached["value"], reason=cached.get("reason"),
                                                    details=cached.get("details") or {}, cached=True, path=path,
                                                    wall_time_s=float(cached.get("wall_time_s") or 0.0)))
                    continue
                if not blocked:
                    progress.log(f"[{done}/{total}] {pm.name} on {sub_id} / {pose_name}")
                record = _compute(scene, pm, sub, pose_name, blocked, store, progress)
                _store(path, {"format": RESULT_FORMAT, **key, **record}, in_scene=store == Path(scene.path))
                results.append(EvaluationResult(**{**base, "unit": record["unit"]}, value=record["value"],
                                                reason=record["reason"], details=record["details"], cached=False,
                                                path=path, wall_time_s=record["wall_time_s"]))
    return Evaluation(scene.name, Path(scene.path), sub_ids, names,
                      {pm.name: pm.describe() for pm in metrics}, results, store)


def _compute(scene: Any, pm: PreparedMetric, sub: Subsequence | None, pose_name: str, blocked: str | None,
             store: Path, progress: Progress) -> dict[str, Any]:
    """One metric on one (subsequence, pose set), as the fields of its stored record (without the key)."""
    from .. import __version__

    started = time.perf_counter()
    if blocked:
        mv = MetricValue(None, pm.unit, reason=blocked)
    else:
        workdir = metric_workdir(store, pm.name)
        try:
            workdir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            if is_read_only_error(e):
                raise read_only_error(workdir, e, in_scene=store == Path(scene.path)) from None
            raise
        try:
            mv = _validate(pm.name, pm.instance.evaluate(scene, scene.pose_set(pose_name), sub, workdir, progress))
        except MetricUnavailableError as e:
            mv = MetricValue(None, pm.unit, reason=e.one_line())
    if mv.value is None and not mv.reason:
        mv = MetricValue(None, mv.unit, mv.details, reason="the metric returned no value")
    seconds = time.perf_counter() - started
    return {"value": float(mv.value) if mv.value is not None else None, "unit": mv.unit or pm.unit,
            "higher_is_better": pm.higher_is_better, "reason": mv.reason, "details": jsonable(mv.details or {}),
            "config": jsonable(_config_dict(pm.config)), "metric_distribution": pm.distribution,
            "metric_version": pm.version, "drivepose_version": __version__, "wall_time_s": round(seconds, 4),
            "computed_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def _store(path: Path, record: dict[str, Any], in_scene: bool) -> None:
    from ..atomic import write_json

    try:
        write_json(path, record)
    except OSError as e:
        if is_read_only_error(e):
            raise read_only_error(path.parent, e, in_scene) from None
        raise


def _config_dict(config: Any) -> dict[str, Any]:
    from ..config import config_to_dict

    return config_to_dict(config)


__all__ = ["WHOLE_SCENE", "whole_scene", "select_subsequences", "select_pose_sets", "pose_set_hash",
           "jsonable", "PreparedMetric", "prepare_metrics", "EvaluationResult", "Evaluation", "run_evaluation",
           "result_path", "metric_workdir", "scene_store"]
