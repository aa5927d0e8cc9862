"""`drivepose plugins new KIND NAME --out DIR`: a plugin package to start from.

```
DIR/pyproject.toml              hatchling; entry point NAME in drivepose.<kind>s; extra `test` (pytest)
DIR/README.md                   what the plugin does; install, check, use, test
DIR/drivepose_NAME/__init__.py
DIR/drivepose_NAME/plugin.py    the Config dataclass (a help comment per field) and the plugin class
DIR/tests/test_plugin.py        the conformance kit (drivepose.testing) on the plugin
```
Each implementation is small and really works. The optimizer smooths the rig positions with a moving average. The
metric is the rig's mean acceleration. The adapter converts a folder that holds poses.csv and LiDAR scans (.npy).
The text comes from `scaffold_templates/` (`{{key}}` placeholders). The package is built in a temporary sibling and
then renamed into place, so DIR ends up holding either the whole package or nothing.
"""
from __future__ import annotations

import importlib.util
import keyword
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from . import __version__
from .atomic import atomic_directory, write_text
from .errors import DriveposeError
from .plugin_api import KINDS

# Template -> path in the package; `{package}` is the import package.
FILES = {
    "common/pyproject.toml.tmpl": "pyproject.toml",
    "KIND/README.md.tmpl": "README.md",
    "common/__init__.py.tmpl": "{package}/__init__.py",
    "KIND/plugin.py.tmpl": "{package}/plugin.py",
    "KIND/test_plugin.py.tmpl": "tests/test_plugin.py",
}
SUMMARY = {"optimizer": "Trajectory smoothing", "metric": "Rig acceleration", "adapter": "LiDAR folder conversion"}
_NAME = re.compile(r"^[a-z][a-z0-9]*([_-][a-z0-9]+)*$")
_PLACEHOLDER = re.compile(r"\{\{(\w+)\}\}")
# Import names of drivepose's own packages, which a plugin package must not shadow.
_RESERVED = {"drivepose", "drivepose_adapters", "drivepose_optimizers", "drivepose_metrics"}


@dataclass(frozen=True)
class PluginNames:
    """Every name the package uses, derived from the plugin's kind and name."""

    kind: str
    name: str  # the entry-point name, as users type it: `--method NAME`, `--metrics NAME`, `convert NAME`
    package: str  # import package, drivepose_<name>
    distribution: str  # drivepose-<name>
    class_name: str  # e.g. SmoothOptimizer
    config_class: str  # e.g. SmoothConfig

    @property
    def group(self) -> str:
        return KINDS[self.kind]

    @classmethod
    def of(cls, kind: str, name: str) -> PluginNames:
        if kind not in KINDS:
            raise DriveposeError(f"unknown plugin kind {kind!r}", "KIND", f"use one of {', '.join(KINDS)}")
        if not _NAME.match(name):
            raise DriveposeError(f"plugin name {name!r} is not lowercase letters and digits joined by '_' or '-'",
                                 "NAME", "use a name such as my_metric or my-metric (it starts with a letter)")
        words = re.split(r"[_-]", name)
        stem = "".join(w.capitalize() for w in words)
        package = "drivepose_" + "_".join(words)
        if package in _RESERVED or keyword.iskeyword(package):
            raise DriveposeError(f"plugin name {name!r} gives the import package {package!r}, which drivepose uses",
                                 "NAME", "choose another name")
        suffix = kind.capitalize()
        class_name = stem if stem.endswith(suffix) else stem + suffix
        return cls(kind, name, package, "drivepose-" + "-".join(words), class_name, stem + "Config")

    def values(self) -> dict[str, str]:
        major, minor = __version__.split(".")[:2]
        return {"kind": self.kind, "name": self.name, "package": self.package, "distribution": self.distribution,
                "class": self.class_name, "config_class": self.config_class, "group": self.group,
                "summary": SUMMARY[self.kind], "drivepose_requirement": f"drivepose>={major}.{minor}"}


def render(template: str, values: dict[str, str], where: str) -> str:
    """`template` with every `{{key}}` replaced; an unknown key is an error (a template and its values disagree)."""
    unknown = sorted({k for k in _PLACEHOLDER.findall(template) if k not in values})
    if unknown:
        raise DriveposeError(f"template placeholders without a value: {unknown}", where,
                             "add them to PluginNames.values()")
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], template)


def _check_free(names: PluginNames, out: Path) -> None:
    from .plugins import list_plugins

    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DriveposeError("the output exists and is not an empty folder", str(out), "choose another --out")
    taken = [p for p in list_plugins(names.kind) if p.name == names.name]
    if taken:
        owner = taken[0].distribution or "DRIVEPOSE_PLUGINS"
        raise DriveposeError(f"{names.kind} {names.name!r} is already provided by {owner}", "NAME",
                             "choose another name: two plugins of one name load neither")
    if importlib.util.find_spec(names.package) is not None:
        raise DriveposeError(f"a package {names.package!r} is already importable", "NAME", "choose another name")


def new_plugin(kind: str, name: str, out: Path | str) -> tuple[PluginNames, list[Path]]:
    """Write the package for plugin `name` of `kind` into `out` (created); returns its names and files."""
    names = PluginNames.of(kind, name)
    out = Path(out)
    _check_free(names, out)
    values = names.values()
    templates = resources.files("drivepose") / "scaffold_templates"
    if out.is_dir():
        out.rmdir()  # empty (checked above): atomic_directory creates it anew
    written = []
    with atomic_directory(out) as tmp:
        for template, target in FILES.items():
            text = (templates / template.replace("KIND", kind)).read_text(encoding="utf-8")
            relative = target.format(package=names.package)
            write_text(tmp / relative, render(text, values, template))
            written.append(out / relative)
    return names, written
