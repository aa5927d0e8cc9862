"""What a plugin implements. Built-ins and third-party packages use exactly these, through entry points.

Entry-point groups: `drivepose.adapters`, `drivepose.optimizers`, `drivepose.metrics`; the entry point's name is
the plugin's name and its value points at the class (`package.module:Class`).

Every plugin class has `name` and `Config` (a dataclass with defaults; users override fields with
`--config file.yaml` and `--set key=value`) and is constructed as `Plugin(config)`. Heavy imports (torch, open3d,
pycolmap) belong inside methods so discovery and `--help` stay fast. `requires` lists the import names of optional
dependencies; loading a plugin checks them and names the extra to install.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, Sequence, runtime_checkable

if TYPE_CHECKING:  # annotations only: `drivepose plugins list` reads KINDS without importing numpy/scipy
    from .model import PoseSet, Subsequence
    from .progress import Progress


@runtime_checkable
class Adapter(Protocol):
    name: ClassVar[str]
    Config: ClassVar[type]

    def __init__(self, config: Any) -> None: ...

    def scenes(self, source: Path | None) -> list[str]:
        """Scene names available under `source` (the dataset root); adapters without a source return one name."""
        ...

    def convert(self, source: Path | None, scene: str | None, out: Path, progress: Progress) -> Path:
        """Write one scene in format v1 to `out` (atomically, via `SceneWriter`) and return its path."""
        ...

    # Optional: `export(self, scene, pose_set: PoseSet, out: Path, progress) -> Path` writes a pose set back into
    # the dataset's own files; `drivepose export --format <adapter name>` calls it (see docs/adapters.md).


@dataclass
class OptimizerResult:
    pose_set: PoseSet  # the new poses, at every original timestamp
    record: dict[str, Any] = field(default_factory=dict)  # config, losses, correction magnitudes, wall time ...


@runtime_checkable
class Optimizer(Protocol):
    name: ClassVar[str]
    Config: ClassVar[type]

    def __init__(self, config: Any) -> None: ...

    def run(self, scene: Any, init: PoseSet, subsequences: Sequence[Subsequence], workdir: Path,
            progress: Progress) -> OptimizerResult:
        """Refine `init` on `subsequences` of `scene`; `workdir` is for checkpoints (resume on rerun)."""
        ...


@dataclass
class MetricValue:
    """One metric on one (scene, subsequence, pose set). `value` is None when the metric could not run."""

    value: float | None
    unit: str = ""
    details: dict[str, Any] = field(default_factory=dict)
    reason: str | None = None  # why it could not run

    @property
    def available(self) -> bool:
        return self.value is not None

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "unit": self.unit, "details": self.details, "reason": self.reason}


@runtime_checkable
class Metric(Protocol):
    name: ClassVar[str]
    unit: ClassVar[str]
    higher_is_better: ClassVar[bool]
    needs: ClassVar[tuple[str, ...]]  # sensor kinds it needs, e.g. ("camera",) or ("camera", "lidar")
    Config: ClassVar[type]

    def __init__(self, config: Any) -> None: ...

    def evaluate(self, scene: Any, poses: PoseSet, subsequence: Subsequence | None, workdir: Path,
                 progress: Progress) -> MetricValue:
        """Score `poses` on `subsequence` (the whole scene when None); cache pose-independent work in `workdir`."""
        ...


KINDS = {"adapter": "drivepose.adapters", "optimizer": "drivepose.optimizers", "metric": "drivepose.metrics"}
