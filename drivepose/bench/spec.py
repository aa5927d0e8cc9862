"""The benchmark file (YAML) and its resolved form, `BenchSpec`.

```yaml
name: synthetic-demo
out: bench-out                      # output folder (relative to this file); default: <file stem>-bench/ beside it
datasets:
  - name: synthetic                 # label in the leaderboard (default: the adapter name, else "scenes")
    adapter: synthetic              # convert first (a scene folder that already holds a scene is reused) ...
    config: {preset: tiny, seed: 0}
    root: scenes                    # converted scenes go to root/<scene name> (default: <out>/scenes/<dataset>)
  - name: mine
    scenes: [scenes/demo]           # ... or scene folders that exist
subsequences: all                   # or a list of ids
poses: [original]                   # pose sets to score, in column order (optimizer entries are appended)
optimizers:
  - method: kiss-icp                # optimizer plugin
    name: kiss-smooth               # the pose set it writes (default: the method name); existing = done
    config: {anchor: smooth, anchor_window_s: 0.1}
metrics: [reprojection, track-length, p2m, prec]   # or `all`, or a mapping metric -> options
reference: ground_truth             # pose set with the true poses, where a scene has it
```
`scenes: [...]` at the top level is short for one dataset of those scene folders. Every key is checked; an unknown
key is an error that names the file and close matches (the same loader as plugin configs, `drivepose.config`).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

from ..errors import ConfigError

BASELINE = "original"
SELECTED = "selected"
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def safe_name(text: str) -> str:
    """A file-name-safe version of a label (datasets, scenes)."""
    return _SAFE.sub("_", str(text)).strip("._") or "unnamed"


# --- the file schema (loaded with drivepose.config, so keys and types are checked) --------------------------
@dataclass
class OptimizerFileEntry:
    method: str  # optimizer plugin name (`drivepose plugins list --kind optimizer`)
    name: str | None = None  # pose set it writes (default: the method name); a pose set of that name = done
    init: str = "original"  # pose set to start from
    config: dict[str, Any] = field(default_factory=dict)  # optimizer options
    config_file: str | None = None  # YAML file of optimizer options (relative to the benchmark file)
    overrides: list[str] = field(default_factory=list)  # `key=value` like `drivepose optimize --set`
    subsequences: Any = None  # subsequences it optimizes (default: the benchmark's)


@dataclass
class DatasetFileEntry:
    name: str | None = None  # label (default: the adapter name, else "scenes")
    scenes: list[str] = field(default_factory=list)  # scene folders (relative to the benchmark file)
    adapter: str | None = None  # convert with this adapter plugin first
    source: str | None = None  # the dataset root the adapter reads (none for synthetic)
    scene_names: list[str] = field(default_factory=list)  # adapter scenes to convert (default: all it lists)
    config: dict[str, Any] = field(default_factory=dict)  # adapter options
    overrides: list[str] = field(default_factory=list)  # adapter options as `key=value`
    subsequence_preset: str | None = None  # the dataset adapters' `subsequence_preset` (auto, kitti360, none ...)
    root: str | None = None  # where converted scenes go (default: <the file's out>/scenes/<dataset name>)


@dataclass
class BenchFile:
    name: str | None = None  # benchmark name (default: the file stem)
    out: str | None = None  # output folder (default: <file stem>-bench/ beside the file)
    scenes: list[str] = field(default_factory=list)  # shorthand: one dataset of these scene folders
    datasets: list[DatasetFileEntry] = field(default_factory=list)
    subsequences: Any = "all"  # 'all' or a list of subsequence ids
    poses: Any = None  # pose sets to score in column order ('all' = every pose set); default [original]
    optimizers: list[OptimizerFileEntry] = field(default_factory=list)
    metrics: Any = "all"  # 'all', a list of names, or a mapping metric -> options
    metric_config: str | None = None  # YAML file metric -> options (as `drivepose evaluate --config`)
    metric_overrides: list[str] = field(default_factory=list)  # `metric.key=value`
    reference: str = "ground_truth"  # pose set of true poses (used where a scene has it)
    include_reference: bool = False  # show the reference as a column (never ranked, never voted for)
    true_error: Literal["absolute", "aligned"] = "absolute"  # sensor poses as stored, or after rigid alignment
    rotation_weight_m_per_deg: float = 0.1  # true error = translation m + weight x rotation deg
    plots: bool = True  # write PNG plots (needs matplotlib)
    select: bool = True  # write the `selected` pose set per scene from the vote
    select_rule: str = "spread"  # spread | majority | borda | family (drivepose.bench.vote)
    close_tolerance: float = 0.01  # relative metric change within which candidates are too close to call


# --- the resolved form --------------------------------------------------------------------------------------
@dataclass
class OptimizerEntry:
    name: str  # pose set it writes
    method: str
    init: str = BASELINE
    config_file: Path | None = None
    overrides: list[str] = field(default_factory=list)
    subsequences: Any = None  # None: the benchmark's

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "method": self.method, "init": self.init,
                "config_file": str(self.config_file) if self.config_file else None, "overrides": list(self.overrides),
                "subsequences": self.subsequences}


@dataclass
class DatasetEntry:
    name: str
    scenes: list[Path] = field(default_factory=list)  # existing scene folders
    adapter: str | None = None
    source: Path | None = None
    scene_names: list[str] = field(default_factory=list)
    adapter_overrides: list[str] = field(default_factory=list)
    root: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "scenes": [str(s) for s in self.scenes], "adapter": self.adapter,
                "source": str(self.source) if self.source else None, "scene_names": list(self.scene_names),
                "adapter_overrides": list(self.adapter_overrides), "root": str(self.root) if self.root else None}


@dataclass
class BenchSpec:
    """Everything `run_bench` needs; built from a benchmark file (`load_bench_file`) or the CLI (`from_cli`)."""

    name: str
    datasets: list[DatasetEntry]
    out: Path
    poses: list[str] = field(default_factory=lambda: [BASELINE])  # columns; 'all' expands per scene
    optimizers: list[OptimizerEntry] = field(default_factory=list)
    subsequences: Any = "all"
    metrics: Any = "all"  # 'all' or names
    metric_config: Path | None = None
    metric_overrides: list[str] = field(default_factory=list)
    reference: str = "ground_truth"
    include_reference: bool = False
    true_error: str = "absolute"
    rotation_weight_m_per_deg: float = 0.1
    plots: bool = True
    select: bool = True
    select_rule: str = "spread"
    close_tolerance: float = 0.01
    force: bool = False  # recompute stored metric results
    source_file: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "datasets": [d.to_dict() for d in self.datasets], "out": str(self.out),
                "poses": list(self.poses), "optimizers": [o.to_dict() for o in self.optimizers],
                "subsequences": self.subsequences, "metrics": self.metrics,
                "metric_config": str(self.metric_config) if self.metric_config else None,
                "metric_overrides": list(self.metric_overrides), "reference": self.reference,
                "include_reference": self.include_reference, "true_error": self.true_error,
                "rotation_weight_m_per_deg": self.rotation_weight_m_per_deg, "plots": self.plots,
                "select": self.select, "select_rule": self.select_rule, "close_tolerance": self.close_tolerance,
                "source_file": str(self.source_file) if self.source_file else None}

    def to_file_dict(self) -> dict[str, Any]:
        """This spec as a benchmark file mapping (absolute paths): `load_bench_file` reads it back."""
        def dataset(d: DatasetEntry) -> dict[str, Any]:
            if d.adapter is None:
                return {"name": d.name, "scenes": [str(s) for s in d.scenes]}
            return {"name": d.name, "adapter": d.adapter, "source": str(d.source) if d.source else None,
                    "scene_names": list(d.scene_names), "overrides": list(d.adapter_overrides),
                    "root": str(d.root) if d.root else None}

        return {"name": self.name, "out": str(self.out), "datasets": [dataset(d) for d in self.datasets],
                "subsequences": self.subsequences, "poses": list(self.poses),
                "optimizers": [{"method": o.method, "name": o.name, "init": o.init,
                                "config_file": str(o.config_file) if o.config_file else None,
                                "overrides": list(o.overrides), "subsequences": o.subsequences}
                               for o in self.optimizers],
                "metrics": self.metrics, "metric_config": str(self.metric_config) if self.metric_config else None,
                "metric_overrides": list(self.metric_overrides), "reference": self.reference,
                "include_reference": self.include_reference, "true_error": self.true_error,
                "rotation_weight_m_per_deg": self.rotation_weight_m_per_deg, "plots": self.plots,
                "select": self.select, "select_rule": self.select_rule, "close_tolerance": self.close_tolerance}


def split_names(spec: str | Sequence[str] | None) -> list[str]:
    if spec is None:
        return []
    items = spec.split(",") if isinstance(spec, str) else [str(s) for s in spec]
    return list(dict.fromkeys(s.strip() for s in items if s and s.strip()))


def flatten_options(prefix: str, options: dict[str, Any]) -> list[str]:
    """{'a': {'b': 1}, 'c': 'x'} -> ['prefix.a.b=1', 'prefix.c=x'] (`--set` overrides; strings as typed)."""
    import yaml

    out = []
    for key, value in options.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict) and value:
            out.extend(flatten_options(full, value))
        elif isinstance(value, str):
            out.append(f"{full}={value}")
        else:
            out.append(f"{full}={yaml.safe_dump(value, default_flow_style=True).strip().removesuffix('...').strip()}")
    return out


def _subsequence_spec(value: Any, where: str) -> Any:
    if value is None or value == "all":
        return "all" if value is not None else None
    if isinstance(value, (str, int)):
        return split_names(str(value))
    if isinstance(value, list):
        return [str(v) for v in value]
    raise ConfigError(f"subsequences must be 'all' or a list of ids, got {value!r}", where)


def load_bench_file(path: Path | str, out: Path | None = None) -> BenchSpec:
    """Read and validate a benchmark file; relative paths are relative to the file's folder."""
    from ..config import load_config

    path = Path(path).resolve()
    raw = load_config(BenchFile, path)
    base = path.parent

    def rel(p: str | None) -> Path | None:
        return None if p in (None, "") else (base / Path(p).expanduser()).resolve()

    file_out = rel(raw.out) or base / f"{safe_name(path.stem)}-bench"
    out_dir = Path(out).resolve() if out is not None else file_out  # converted scenes stay under the file's out
    datasets = _file_datasets(raw, path, rel, file_out)
    optimizers = _file_optimizers(raw, path, rel)
    metrics, overrides = _file_metrics(raw.metrics, path)
    spec = BenchSpec(raw.name or path.stem, datasets, out_dir, _file_poses(raw.poses, path), optimizers,
                     _subsequence_spec(raw.subsequences, f"{path}: subsequences"), metrics, rel(raw.metric_config),
                     overrides + list(raw.metric_overrides), raw.reference, raw.include_reference, raw.true_error,
                     raw.rotation_weight_m_per_deg, raw.plots, raw.select, raw.select_rule, raw.close_tolerance,
                     source_file=path)
    check_spec(spec, str(path))
    return spec


def _file_datasets(raw: BenchFile, path: Path, rel: Callable[[str | None], Path | None],
                   file_out: Path) -> list[DatasetEntry]:
    """The datasets of a benchmark file (`scenes:` first, as one dataset), checked: each has scenes or an adapter,
    and a distinct name."""
    datasets: list[DatasetEntry] = []
    if raw.scenes:
        datasets.append(DatasetEntry("scenes", [rel(s) for s in raw.scenes]))
    for i, d in enumerate(raw.datasets):
        where = f"{path}: datasets[{i}]"
        if not d.scenes and not d.adapter:
            raise ConfigError("a dataset needs `scenes` (scene folders) or an `adapter` to convert with", where,
                              "add scenes: [path/to/scene] or adapter: synthetic")
        if d.scenes and d.adapter:
            raise ConfigError("a dataset has either `scenes` or an `adapter`, not both", where,
                              "split it into two datasets")
        if d.subsequence_preset is not None and not d.adapter:
            raise ConfigError("subsequence_preset applies when converting; these scenes have their subsequences",
                              f"{where}.subsequence_preset",
                              "reconvert them with --set subsequence_preset=..., or use an `adapter` dataset")
        label = d.name or d.adapter or "scenes"
        preset = [f"subsequence_preset={d.subsequence_preset}"] if d.subsequence_preset is not None else []
        datasets.append(DatasetEntry(label, [rel(s) for s in d.scenes], d.adapter, rel(d.source),
                                     list(d.scene_names), flatten_options("", d.config) + list(d.overrides) + preset,
                                     (rel(d.root) or file_out / "scenes" / safe_name(label)) if d.adapter
                                     else None))
    if not datasets:
        raise ConfigError("the benchmark has no scenes", str(path), "add `scenes: [...]` or `datasets: [...]`")
    labels = [d.name for d in datasets]
    dupes = sorted({n for n in labels if labels.count(n) > 1})
    if dupes:
        raise ConfigError(f"two datasets are named {dupes[0]!r}", f"{path}: datasets", "give each a distinct name")
    return datasets


def _file_optimizers(raw: BenchFile, path: Path, rel: Callable[[str | None], Path | None]) -> list[OptimizerEntry]:
    """The optimizer entries of a benchmark file; each needs a `method`."""
    optimizers = []
    for i, o in enumerate(raw.optimizers):
        where = f"{path}: optimizers[{i}]"
        if not o.method:
            raise ConfigError("an optimizer entry needs `method`", where, "e.g. method: kiss-icp")
        optimizers.append(OptimizerEntry(o.name or o.method, o.method, o.init, rel(o.config_file),
                                         flatten_options("", o.config) + list(o.overrides),
                                         _subsequence_spec(o.subsequences, f"{where}.subsequences")))
    return optimizers


def _file_metrics(metrics: Any, path: Path) -> tuple[Any, list[str]]:
    """(`all` or metric names, `metric.key=value` overrides) of a file's `metrics:` ('all', a list, or a mapping
    metric -> options)."""
    overrides: list[str] = []
    if isinstance(metrics, dict):
        for metric, options in metrics.items():
            if options is not None and not isinstance(options, dict):
                raise ConfigError(f"options of metric {metric!r} must be a mapping", f"{path}: metrics.{metric}")
            overrides += flatten_options(str(metric), options or {})
        return [str(m) for m in metrics], overrides
    if isinstance(metrics, str):
        return ("all" if metrics.strip() == "all" else split_names(metrics)), overrides
    if isinstance(metrics, list):
        return [str(m) for m in metrics], overrides
    raise ConfigError(f"metrics must be 'all', a list or a mapping, got {metrics!r}", f"{path}: metrics")


def _file_poses(poses: Any, path: Path) -> list[str]:
    """The pose set columns of a file's `poses:` (default: the baseline alone)."""
    if poses is None:
        return [BASELINE]
    if isinstance(poses, (str, list)):
        return split_names(poses)
    raise ConfigError(f"poses must be a list of pose set names, got {poses!r}", f"{path}: poses")


def from_cli(scenes: Sequence[Path], poses: str = "all", metrics: str = "all", subsequences: str = "all",
             out: Path | None = None, **options: Any) -> BenchSpec:
    """The spec of `drivepose bench SCENE... --poses ... --metrics ...`: scenes grouped into datasets by the adapter
    that converted them (scene.json `source.adapter`); `--out` defaults to SCENE/bench/ for one scene."""
    import json

    if not scenes:
        raise ConfigError("no scene given", "drivepose bench", "pass SCENE folders or a benchmark file")
    groups: dict[str, list[Path]] = {}
    for s in scenes:
        s = Path(s).resolve()
        adapter = "scenes"
        try:
            adapter = str((json.loads((s / "scene.json").read_text()).get("source") or {}).get("adapter") or adapter)
        except (OSError, ValueError, AttributeError):
            pass  # opening the scene later gives the proper error
        groups.setdefault(adapter, []).append(s)
    if out is None:
        if len(scenes) > 1:
            raise ConfigError("several scenes need an output folder", "drivepose bench", "pass --out DIR")
        out = Path(scenes[0]).resolve() / "bench"
    name = options.pop("name", None) or (Path(scenes[0]).resolve().name if len(scenes) == 1 else "bench")
    metric_list: Any = "all" if metrics.strip() == "all" else split_names(metrics)
    sub_spec: Any = "all" if subsequences.strip() == "all" else split_names(subsequences)
    spec = BenchSpec(name, [DatasetEntry(k, v) for k, v in groups.items()], Path(out).resolve(),
                     split_names(poses) or ["all"], options.pop("optimizers", []), sub_spec, metric_list, **options)
    check_spec(spec, "drivepose bench")
    return spec


def check_spec(spec: BenchSpec, where: str) -> None:
    names = [o.name for o in spec.optimizers]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"two optimizer entries write pose set {dupes[0]!r}", where, "give each a distinct `name`")
    from ..optimization import POSE_SET_NAME

    for n in names:
        if not POSE_SET_NAME.match(n):
            raise ConfigError(f"{n!r} cannot name a pose set", where, "use letters, digits, '_', '.', '-'")
        if n in (BASELINE, spec.reference, SELECTED):
            raise ConfigError(f"an optimizer entry cannot write pose set {n!r}", where, "choose another `name`")
    if spec.rotation_weight_m_per_deg < 0:
        raise ConfigError("rotation_weight_m_per_deg must be >= 0", where)
    from .vote import SELECT_RULES

    if spec.select_rule not in SELECT_RULES:
        raise ConfigError(f"select_rule must be one of {', '.join(SELECT_RULES)}, got {spec.select_rule!r}", where)
    if not 0 <= spec.close_tolerance < 1:
        raise ConfigError(f"close_tolerance must be in [0, 1), got {spec.close_tolerance!r}", where)
    if spec.true_error not in ("absolute", "aligned"):
        raise ConfigError(f"true_error must be 'absolute' or 'aligned', got {spec.true_error!r}", where)


__all__ = ["BenchSpec", "BenchFile", "DatasetEntry", "OptimizerEntry", "load_bench_file", "from_cli", "safe_name",
           "split_names", "flatten_options", "BASELINE", "SELECTED"]
