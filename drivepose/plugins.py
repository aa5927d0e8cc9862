"""Plugin discovery and loading: adapters, optimizers and metrics, built-in or third-party, through entry points.

```python
from drivepose.plugins import list_plugins, load_plugin, create_plugin

list_plugins("metric")                        # -> [PluginInfo(...)], reads metadata only, imports nothing
Optimizer = load_plugin("optimizer", "moisst")  # imports the class, checks the protocol and optional deps
optimizer = create_plugin("optimizer", "moisst", overrides=["iterations=200"])
```

Discovery reads entry-point metadata (`importlib.metadata.entry_points`) of the groups in `KINDS`
(`drivepose.adapters`, `drivepose.optimizers`, `drivepose.metrics`) and imports no plugin code until one is
loaded, so `drivepose --help` and `drivepose plugins list` stay fast.

Development override: the environment variable `DRIVEPOSE_PLUGINS` adds or replaces entries without installing
anything, e.g. `DRIVEPOSE_PLUGINS="optimizer:myopt=mypkg.mod:MyOpt;metric:m2=pkg:Cls"` (entries separated by `;`,
each `KIND:NAME=MODULE:ATTR`). An env entry wins over installed entry points of the same name, which is also the
way to settle two distributions claiming one name.
"""
from __future__ import annotations

import difflib
import importlib
import importlib.util
import os
import re
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any, Iterable

from .errors import MissingDependencyError, PluginError
from .plugin_api import KINDS

ENV_VAR = "DRIVEPOSE_PLUGINS"

# Attributes each kind of plugin class must have (see drivepose.plugin_api).
REQUIRED_ATTRIBUTES: dict[str, tuple[str, ...]] = {
    "adapter": ("name", "Config", "scenes", "convert"),
    "optimizer": ("name", "Config", "run"),
    "metric": ("name", "unit", "higher_is_better", "needs", "Config", "evaluate"),
}

# Import names whose package name on PyPI differs (used only to word "pip install ..." hints).
_PACKAGE_OF_IMPORT = {"PIL": "pillow", "yaml": "pyyaml", "cv2": "opencv-python", "sklearn": "scikit-learn",
                      "skimage": "scikit-image", "pytorch3d": "pytorch3d", "tcnn": "tinycudann"}

_TARGET_RE = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")


@dataclass(frozen=True)
class PluginInfo:
    """One plugin as discovered, before anything is imported."""

    name: str
    kind: str  # 'adapter' | 'optimizer' | 'metric'
    distribution: str | None  # the installed distribution that declares it (None for env entries)
    version: str | None
    target: str  # 'module:attr'
    source: str  # 'entry-point' | 'env'
    conflicts: tuple[str, ...] = field(default=())  # other distributions claiming the same name

    @property
    def group(self) -> str:
        return KINDS[self.kind]

    @property
    def module(self) -> str:
        return self.target.split(":", 1)[0]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["conflicts"] = list(self.conflicts)
        return d


# --- discovery ---------------------------------------------------------------------------------------------
def _check_kind(kind: str) -> str:
    if kind in KINDS:
        return kind
    singular = {v: k for k, v in KINDS.items()}.get(kind) or (kind[:-1] if kind.endswith("s") else None)
    if singular in KINDS:
        return singular
    raise PluginError(f"unknown plugin kind {kind!r}", None, f"use one of {', '.join(KINDS)}")


def _entry_point_records(group: str) -> list[tuple[str, str, str | None, str | None]]:
    """(name, value, distribution, version) for every entry point of `group`; metadata only, no imports."""
    from importlib.metadata import entry_points

    records = []
    for ep in entry_points(group=group):
        dist = getattr(ep, "dist", None)
        name = version = None
        if dist is not None:
            try:
                name, version = dist.name, dist.version
            except Exception:  # noqa: BLE001 - broken metadata of an unrelated distribution must not break listing
                pass
        records.append((ep.name, ep.value.strip(), name, version))
    return records


def _normalize_dist(name: str | None) -> str | None:
    return None if name is None else re.sub(r"[-_.]+", "-", name).lower()


def parse_env(value: str | None = None) -> list[PluginInfo]:
    """Entries of `DRIVEPOSE_PLUGINS` (or `value`): `KIND:NAME=MODULE:ATTR` separated by `;` (or newlines)."""
    text = os.environ.get(ENV_VAR, "") if value is None else value
    infos = []
    for raw in re.split(r"[;\n]", text):
        entry = raw.strip()
        if not entry:
            continue
        m = re.match(r"^([A-Za-z]+)\s*:\s*([A-Za-z0-9_.\-]+)\s*=\s*(\S+)$", entry)
        if not m:
            raise PluginError(f"malformed entry {entry!r}", f"environment variable {ENV_VAR}",
                              "write KIND:NAME=MODULE:ATTR, entries separated by ';' "
                              "(e.g. optimizer:myopt=mypkg.mod:MyOpt)")
        kind, name, target = m.groups()
        try:
            kind = _check_kind(kind.lower())
        except PluginError:
            raise PluginError(f"unknown plugin kind {kind!r} in entry {entry!r}", f"environment variable {ENV_VAR}",
                              f"use one of {', '.join(KINDS)}") from None
        if not _TARGET_RE.match(target):
            raise PluginError(f"target {target!r} of entry {entry!r} is not MODULE:ATTR",
                              f"environment variable {ENV_VAR}", "e.g. mypkg.module:MyClass")
        infos.append(PluginInfo(name, kind, None, None, target, "env"))
    return infos


def _discover(kind: str) -> dict[str, list[PluginInfo]]:
    """name -> claims (one element unless several distributions claim the name); env entries replace them."""
    claims: dict[str, list[PluginInfo]] = {}
    seen: set[tuple[str, str, str | None]] = set()
    for name, value, dist, version in _entry_point_records(KINDS[kind]):
        key = (name, value, _normalize_dist(dist))
        if key in seen:  # an editable install can show the same distribution twice
            continue
        seen.add(key)
        claims.setdefault(name, []).append(PluginInfo(name, kind, dist, version, value, "entry-point"))
    for info in parse_env():
        if info.kind == kind:
            claims[info.name] = [info]
    out = {}
    for name, infos in claims.items():
        if len(infos) > 1:
            infos = [PluginInfo(i.name, i.kind, i.distribution, i.version, i.target, i.source,
                                tuple(f"{o.distribution} ({o.target})" for o in infos if o is not i))
                     for i in infos]
        out[name] = infos
    return out


def list_plugins(kind: str | None = None) -> list[PluginInfo]:
    """Every discovered plugin (of `kind`, or of all kinds), sorted by kind then name; imports nothing.

    A name claimed by two distributions appears once per claim, with `conflicts` naming the others.
    """
    kinds = list(KINDS) if kind is None else [_check_kind(kind)]
    out = []
    for k in kinds:
        for _name, infos in sorted(_discover(k).items()):
            out.extend(infos)
    return out


def plugin_names(kind: str) -> list[str]:
    return sorted(_discover(_check_kind(kind)))


def find_plugin(kind: str, name: str) -> PluginInfo:
    """The one `PluginInfo` for (kind, name); `PluginError` when unknown or claimed by two distributions."""
    kind = _check_kind(kind)
    found = _discover(kind)
    if name not in found:
        available = sorted(found)
        close = difflib.get_close_matches(name, available, n=3, cutoff=0.5)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
        listing = f"available: {', '.join(available)}" if available else f"no {kind} plugins are installed"
        raise PluginError(f"unknown {kind} {name!r}", f"entry-point group {KINDS[kind]}",
                          f"{hint}{listing}; install the package that provides it or set {ENV_VAR}")
    infos = found[name]
    if len(infos) > 1:
        claims = ", ".join(f"{i.distribution} ({i.target})" for i in infos)
        raise PluginError(f"{kind} {name!r} is claimed by {len(infos)} distributions: {claims}",
                          f"entry-point group {KINDS[kind]}",
                          f"uninstall one of them (pip uninstall {infos[-1].distribution}) or choose one with "
                          f"{ENV_VAR}=\"{kind}:{name}={infos[0].target}\"")
    return infos[0]


# --- loading -----------------------------------------------------------------------------------------------
def _requirement_extra(distribution: str | None, import_name: str) -> str | None:
    """The extra of `distribution` whose requirements include the package providing `import_name`, if any."""
    if not distribution:
        return None
    from importlib.metadata import PackageNotFoundError, requires

    try:
        reqs = requires(distribution) or []
    except PackageNotFoundError:
        return None
    wanted = {_normalize_dist(import_name), _normalize_dist(_PACKAGE_OF_IMPORT.get(import_name, import_name))}
    for req in reqs:
        m = re.match(r"^\s*([A-Za-z0-9_.\-]+)[^;]*;(.*)$", req)
        if not m or _normalize_dist(m.group(1)) not in wanted:
            continue
        extra = re.search(r"extra\s*==\s*['\"]([^'\"]+)['\"]", m.group(2))
        if extra:
            return extra.group(1)
    return None


def _distribution_of_module(module: str) -> str | None:
    """Best effort: the installed distribution providing the top-level package of `module` (error paths only)."""
    try:
        from importlib.metadata import packages_distributions

        dists = packages_distributions().get(module.split(".")[0], [])
        return dists[0] if dists else None
    except Exception:  # noqa: BLE001
        return None


def _install_hint(info: PluginInfo, import_name: str, extra: str | None) -> str:
    dist = info.distribution or _distribution_of_module(info.module)
    top = import_name.split(".")[0]
    package = _PACKAGE_OF_IMPORT.get(top, top)
    if extra is None:
        extra = _requirement_extra(dist, top)
    if extra and dist:
        return f"pip install '{dist}[{extra}]' (or pip install {package})"
    return f"pip install {package}"


def _missing(info: PluginInfo, import_name: str, extra: str | None = None) -> MissingDependencyError:
    return MissingDependencyError(
        f"{info.kind} {info.name!r} needs the optional package {import_name!r}, which is not installed",
        f"{info.target} from {info.distribution or info.source}", _install_hint(info, import_name, extra))


def _find_spec(import_name: str):
    top = import_name.split(".")[0]
    try:
        if top != import_name and importlib.util.find_spec(top) is None:  # don't import parents needlessly
            return None
        return importlib.util.find_spec(import_name)
    except (ImportError, ValueError):  # a missing parent package, or a module without __spec__
        return None


def _import_target(info: PluginInfo) -> Any:
    module_name, _, attr_path = info.target.partition(":")
    where = f"{info.target} from {info.distribution or info.source}"
    fix = (f"reinstall {info.distribution} or correct its entry point" if info.distribution
           else f"correct {ENV_VAR}")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        missing = e.name or ""
        if missing and (module_name == missing or module_name.startswith(missing + ".")):
            raise PluginError(f"cannot import {info.kind} {info.name!r}: module {missing!r} not found", where,
                              fix) from None
        if missing.split(".")[0] == module_name.split(".")[0]:  # a module of the plugin's own package
            raise PluginError(f"importing {info.kind} {info.name!r} failed: module {missing!r} not found", where,
                              fix) from None
        raise _missing(info, missing or str(e)) from None
    except Exception as e:  # any import-time failure of plugin code, named with its target
        raise PluginError(f"importing {info.kind} {info.name!r} failed: {type(e).__name__}: {e}", where,
                          f"fix the plugin's module {module_name} (run `python -c 'import {module_name}'`)") from e
    for part in attr_path.split(".") if attr_path else []:
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{info.kind} {info.name!r}: module {module_name!r} has no attribute {attr_path!r}",
                              where, fix) from None
    return obj


def check_protocol(kind: str, cls: Any, name: str | None = None) -> None:
    """`PluginError` unless `cls` is a class with the attributes of the `kind` protocol and a dataclass Config."""
    kind = _check_kind(kind)
    label = f"{kind} {name!r}" if name else f"{kind} class {getattr(cls, '__qualname__', cls)!r}"
    where = f"{getattr(cls, '__module__', '?')}:{getattr(cls, '__qualname__', '?')}"
    if not isinstance(cls, type):
        raise PluginError(f"{label} is a {type(cls).__name__}, not a class", where,
                          "point the entry point at the plugin class (module:Class)")
    missing = [a for a in REQUIRED_ATTRIBUTES[kind] if not hasattr(cls, a)]
    if missing:
        raise PluginError(f"{label} lacks {', '.join(missing)} of the {kind} protocol", where,
                          "see drivepose.plugin_api and docs/plugins.md")
    config = cls.Config
    if not (isinstance(config, type) and is_dataclass(config)):
        raise PluginError(f"{label}: Config is not a dataclass", where, "decorate Config with @dataclass")
    methods = {"adapter": ("scenes", "convert"), "optimizer": ("run",), "metric": ("evaluate",)}[kind]
    not_callable = [m for m in methods if not callable(getattr(cls, m))]
    if not_callable:
        raise PluginError(f"{label}: {', '.join(not_callable)} is not callable", where, "define it as a method")
    requires = getattr(cls, "requires", {})
    if not isinstance(requires, dict):
        raise PluginError(f"{label}: requires must be a dict of import name -> extra", where,
                          "e.g. requires = {'torch': 'nerf'}")


def check_requirements(info: PluginInfo, cls: type) -> None:
    """`MissingDependencyError` for the first import name in `cls.requires` that cannot be found."""
    for import_name, extra in (getattr(cls, "requires", None) or {}).items():
        if _find_spec(import_name) is None:
            raise _missing(info, import_name, extra or None)


def load_plugin(kind: str, name: str, requirements: bool = True) -> type:
    """Import the plugin class of (kind, name), check the protocol and (unless `requirements=False`) that the
    optional dependencies it declares in `requires` are installed."""
    info = find_plugin(kind, name)
    cls = _import_target(info)
    check_protocol(info.kind, cls, info.name)
    if requirements:
        check_requirements(info, cls)
    return cls


def create_plugin(kind: str, name: str, overrides: Iterable[str] = (), config_file: os.PathLike | str | None = None,
                  config: Any = None) -> Any:
    """An instance of the plugin, configured from `config` or from `config_file` + `key=value` overrides."""
    from pathlib import Path

    from .config import load_config

    cls = load_plugin(kind, name)
    if config is None:
        config = load_config(cls.Config, Path(config_file) if config_file else None, list(overrides))
    return cls(config)


def plugin_info(kind: str, name: str) -> PluginInfo:
    """Alias of `find_plugin` for symmetry with `list_plugins`."""
    return find_plugin(kind, name)


__all__ = ["ENV_VAR", "PluginInfo", "list_plugins", "plugin_names", "find_plugin", "plugin_info", "load_plugin",
           "create_plugin", "check_protocol", "check_requirements", "parse_env"]
