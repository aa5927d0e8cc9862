"""The plugin class shared by the neural-rendering optimizers (`moisst`, `soac`, `nerfacto`).

Each plugin states only what differs: its `name`, `Config`, `validate` (as a staticmethod) and a staticmethod
`runner()` that imports and returns its run function, so torch and the neural-field machinery load when `run` is
called, not at discovery (`moisst/__init__.py` is the shortest example). Not a plugin itself (no entry point);
importing it is cheap.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, ClassVar, Sequence


class RenderingOptimizer:
    """Validates its config at construction; `run` hands it to the plugin's run function."""

    name: ClassVar[str]
    requires: ClassVar[dict[str, str]] = {"torch": "nerf"}
    Config: ClassVar[type]

    def __init__(self, config: Any = None):
        self.config = self.validate(config or self.Config())

    @staticmethod
    def validate(config: Any) -> Any:
        """The config, checked (raises `ConfigError`); each plugin sets its own."""
        raise NotImplementedError

    @staticmethod
    def runner() -> Callable[..., Any]:
        """The run function `(config, scene, init, subsequences, workdir, progress) -> OptimizerResult`."""
        raise NotImplementedError

    def run(self, scene: Any, init: Any, subsequences: Sequence[Any], workdir: Path | None, progress: Any):
        """Refine `init` on `subsequences` of `scene`; checkpoints go to `workdir` (a rerun resumes)."""
        return self.runner()(self.config, scene, init, list(subsequences), workdir, progress)


__all__ = ["RenderingOptimizer"]
