"""Plugin configuration: dataclasses loaded from YAML and `--set key=value` overrides, saved back as plain YAML.

```python
@dataclass
class Schedule:
    warmup: int = 100

@dataclass
class Config:
    lr: float = 1e-3
    device: Literal["auto", "cpu", "cuda"] = "auto"
    schedule: Schedule = field(default_factory=Schedule)

config = load_config(Config, Path("opt.yaml"), ["lr=0.01", "schedule.warmup=50"])
save_config(config, run_dir / "config.yaml", extra={"method": "moisst"})
```

Values of `--set` are parsed as YAML (`3`, `0.5`, `true`, `[1, 2]`, `null`); a `str` field keeps the text as
typed. Values are checked and coerced against the field types (int, float, bool, str, Path, Optional/Union,
list, tuple, dict, Literal, Enum, nested dataclasses). Unknown keys are errors that name the key, the file and
close matches.

A file written by `save_config` has the config under `config:` next to `drivepose_version` and `git_commit`;
`load_config` accepts it as well as a plain mapping of fields, so a saved `config.yaml` can be passed back to
`--config` to rerun with the same settings.

Execution fields (`EXECUTION_FIELDS = ("num_threads",)` on a Config class) change how a result is computed, not
the result; `result_config_dict` leaves them out, so the metric results' cache key does not depend on them.
"""
from __future__ import annotations

import collections.abc as _abc
import dataclasses
import difflib
import enum
import functools
import subprocess
import sys
import types
import typing
from pathlib import Path, PurePath
from typing import Any, Iterable, Literal, Union

from .errors import ConfigError

_MISSING = object()


class _Raw:
    """A `--set` value: the text as typed and its YAML parse (or `_MISSING` if it is not valid YAML)."""

    __slots__ = ("text", "parsed")

    def __init__(self, text: str, parsed: Any):
        self.text = text
        self.parsed = parsed


class _Mismatch(Exception):
    """A value does not fit a type; the message says what was expected."""


# --- type resolution --------------------------------------------------------------------------------------
@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - classes defined in functions, forward refs: resolve field by field
        module = sys.modules.get(cls.__module__)
        namespace = {**vars(typing), **(vars(module) if module else {})}
        hints = {}
        for f in dataclasses.fields(cls):
            tp = f.type
            if isinstance(tp, str):
                try:
                    tp = eval(tp, namespace, {cls.__name__: cls})  # noqa: S307 - annotations of the plugin's own code
                except Exception:  # noqa: BLE001
                    tp = Any
            hints[f.name] = tp
        return hints


def field_types(cls: type) -> dict[str, Any]:
    """Resolved annotation of each dataclass field."""
    hints = _hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def type_name(tp: Any) -> str:
    """A short human name of a type annotation (`float`, `list[int]`, `'cpu' | 'cuda'`, `int | None`)."""
    if tp is Any:
        return "any"
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in args)
    if origin in (Union, types.UnionType):
        return " | ".join(type_name(a) for a in args)
    if origin is not None:
        name = getattr(origin, "__name__", str(origin))
        return f"{name}[{', '.join('...' if a is Ellipsis else type_name(a) for a in args)}]" if args else name
    if tp is type(None):
        return "None"
    return getattr(tp, "__name__", str(tp))


# --- coercion ---------------------------------------------------------------------------------------------
def _value(v: Any) -> Any:
    if isinstance(v, _Raw):
        if v.parsed is _MISSING:
            raise _Mismatch(f"{v.text!r} is not a valid YAML value")
        return v.parsed
    return v


def _describe(v: Any) -> str:
    if isinstance(v, _Raw):
        return repr(v.text)
    return f"{v!r} ({type(v).__name__})"


def _untyped(v: Any) -> Any:
    """A value for an `Any` field: parsed YAML, also inside mappings and lists built from dotted overrides."""
    x = _plain(_value(v))
    if isinstance(x, dict):
        return {k: _untyped(item) for k, item in x.items()}
    if isinstance(x, list):
        return [_untyped(item) for item in x]
    return x


def _coerce(v: Any, tp: Any, path: str, ctx: _Context) -> Any:
    """`v` as a value of type `tp` (raises `_Mismatch` saying what was expected)."""
    if tp is Any or tp is object:
        return _untyped(v)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Annotated:
        return _coerce(v, args[0], path, ctx)
    if origin in (Union, types.UnionType):
        return _coerce_union(v, tp, args, path, ctx)
    if origin is Literal:
        return _coerce_literal(v, args)
    if tp in _SCALARS:
        return _SCALARS[tp](v)
    if isinstance(tp, type) and issubclass(tp, PurePath):
        return _coerce_path(v, tp)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return _coerce_enum(v, tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _coerce_dataclass(v, tp, path, ctx)
    if origin in (list, tuple, set, frozenset) or tp in (list, tuple, set, frozenset) or origin in _SEQUENCE_ORIGINS:
        return _coerce_sequence(v, tp, origin, args, path, ctx)
    if origin is dict or tp is dict or origin in _MAPPING_ORIGINS:
        return _coerce_mapping(v, args, path, ctx)
    # Anything else (a class the plugin chose): accept an instance, else try calling the type with the value.
    x = _value(v)
    if isinstance(tp, type) and isinstance(x, tp):
        return x
    try:
        return tp(x)
    except Exception:  # noqa: BLE001 - any failure of the plugin's type means the value does not fit
        raise _Mismatch(f"expected {type_name(tp)}, got {_describe(v)}") from None


def _coerce_union(v: Any, tp: Any, args: tuple, path: str, ctx: _Context) -> Any:
    if type(None) in args and (_value_or_none(v) is None):
        return None
    others = [a for a in args if a is not type(None)]
    # A string alternative takes the text as typed only when nothing else fits.
    ordered = [a for a in others if a is not str] + [a for a in others if a is str]
    for a in ordered:
        try:
            return _coerce(v, a, path, ctx)
        except _Mismatch:
            pass
    raise _Mismatch(f"expected {type_name(tp)}, got {_describe(v)}")


def _coerce_literal(v: Any, args: tuple) -> Any:
    candidates = [v.parsed, v.text] if isinstance(v, _Raw) else [v]
    for c in candidates:
        for a in args:
            if c == a and type(c) is type(a):
                return a
    raise _Mismatch(f"expected one of {', '.join(repr(a) for a in args)}, got {_describe(v)}")


def _coerce_none(v: Any) -> None:
    if _value_or_none(v) is None:
        return None
    raise _Mismatch(f"expected null, got {_describe(v)}")


def _coerce_str(v: Any) -> str:
    if isinstance(v, _Raw):
        return v.text
    if isinstance(v, str):
        return v
    raise _Mismatch(f"expected a string, got {_describe(v)}; quote it")


def _coerce_bool(v: Any) -> bool:
    x = _value(v)
    if isinstance(x, bool):
        return x
    raise _Mismatch(f"expected true or false, got {_describe(v)}")


def _coerce_int(v: Any) -> int:
    x = _value(v)
    if isinstance(x, int) and not isinstance(x, bool):
        return x
    if isinstance(x, float) and x.is_integer():
        return int(x)
    raise _Mismatch(f"expected an integer, got {_describe(v)}")


def _coerce_float(v: Any) -> float:
    x = _value(v)
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return float(x)
    if isinstance(x, str):  # YAML 1.1 reads `1e-3` (no dot) as a string
        try:
            return float(x)
        except ValueError:
            pass
    raise _Mismatch(f"expected a number, got {_describe(v)}")


_SCALARS = {type(None): _coerce_none, str: _coerce_str, bool: _coerce_bool, int: _coerce_int, float: _coerce_float}


def _coerce_path(v: Any, tp: type) -> PurePath:
    if isinstance(v, _Raw):
        return tp(v.text)
    if isinstance(v, (str, PurePath)):
        return tp(v)
    raise _Mismatch(f"expected a path, got {_describe(v)}")


def _coerce_enum(v: Any, tp: type) -> enum.Enum:
    x = _value(v)
    for member in tp:
        if x == member.value or x == member.name or x is member:
            return member
    raise _Mismatch(f"expected one of {', '.join(repr(m.value) for m in tp)}, got {_describe(v)}")


def _coerce_dataclass(v: Any, tp: type, path: str, ctx: _Context) -> Any:
    x = _value(v)
    if isinstance(x, tp):
        return x
    if x is None:
        x = {}
    if not isinstance(x, dict):
        raise _Mismatch(f"expected a mapping of {tp.__name__} fields, got {_describe(v)}")
    return _build(tp, x, path, ctx)


def _coerce_sequence(v: Any, tp: Any, origin: Any, args: tuple, path: str, ctx: _Context) -> Any:
    x = _value(v)
    if not isinstance(x, (list, tuple)):
        raise _Mismatch(f"expected a list, got {_describe(v)}")
    if (origin or tp) is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
        if len(x) != len(args):
            raise _Mismatch(f"expected {len(args)} items ({type_name(tp)}), got {len(x)}")
        return tuple(_coerce(item, a, f"{path}[{i}]", ctx) for i, (item, a) in enumerate(zip(x, args)))
    item_type = args[0] if args else Any
    items = [_coerce(item, item_type, f"{path}[{i}]", ctx) for i, item in enumerate(x)]
    container = origin or tp
    if container in (tuple, set, frozenset):
        return container(items)
    return items


def _coerce_mapping(v: Any, args: tuple, path: str, ctx: _Context) -> dict:
    x = _value(v)
    if not isinstance(x, dict):
        raise _Mismatch(f"expected a mapping, got {_describe(v)}")
    kt, vt = args if len(args) == 2 else (Any, Any)
    return {_coerce(k, kt, path, ctx): _coerce(val, vt, f"{path}.{k}", ctx) for k, val in x.items()}


_SEQUENCE_ORIGINS = (_abc.Sequence, _abc.MutableSequence)
_MAPPING_ORIGINS = (_abc.Mapping, _abc.MutableMapping)


def _value_or_none(v: Any) -> Any:
    if isinstance(v, _Raw):
        return None if v.text.strip() in ("", "null", "~", "None", "none") or v.parsed is None else v.parsed
    return v


def _plain(x: Any) -> Any:
    return x.text if isinstance(x, _Raw) else x


class _Context:
    def __init__(self, file: Path | None, overridden: set[str], root: type | None = None, key_prefix: str = ""):
        self.file = file
        self.overridden = overridden
        self.root = root  # the config class being built (its keys are the hints' candidates)
        self.key_prefix = key_prefix  # what the user typed before the keys (`reprojection.` of a metric override)

    def name(self, path: str) -> str:
        """`path` as the user writes it (`--set NAME=...`)."""
        return f"{self.key_prefix}{path}" if path else self.key_prefix.rstrip(".")

    def where(self, path: str) -> str:
        if path.split("[")[0] in self.overridden:
            return f"--set {self.name(path)}"
        if self.file is not None:
            return f"{self.file}: {self.name(path)}" if path or self.key_prefix else str(self.file)
        return self.name(path) or "config"


RENAMED_KEYS_ATTRIBUTE = "RENAMED_KEYS"


def _unknown_key(cls: type, key: str, path: str, ctx: _Context) -> ConfigError:
    full = f"{path}.{key}" if path else key
    typed = _typed_key(full, ctx)
    where = f"--set {ctx.name(typed)}" if typed in ctx.overridden else (f"{ctx.file}" if ctx.file else "config")
    renamed = (getattr(cls, RENAMED_KEYS_ATTRIBUTE, None) or {}).get(key)
    if renamed is not None:  # a flat key of an earlier release, now in a section
        new = f"{path}.{renamed}" if path else renamed
        return ConfigError(f"config key {ctx.name(full)!r} is now {ctx.name(new)!r}", where,
                           f"write --set {ctx.name(new)}=... (YAML: the {renamed.split('.')[0]!r} section)")
    return ConfigError(f"unknown config key {ctx.name(full)!r} for {cls.__name__}", where,
                       _unknown_key_fix(cls, typed[len(path) + 1 if path else 0:], ctx))


def _typed_key(full: str, ctx: _Context) -> str:
    """The whole key the user typed that `full` starts (`photometrc.blur_px` for an unknown `photometrc`)."""
    typed = sorted(k for k in ctx.overridden if k.startswith(full + "."))
    return typed[0] if typed else full


def _unknown_key_fix(cls: type, typed: str, ctx: _Context) -> str:
    """The closest real keys of `cls` (relative to it, as the error names its section) and how to list them all."""
    keys = [f.name for f in describe_config(cls)]
    close = closest_keys(typed, keys)
    if close:
        hint = f"did you mean {_or(close)}? "
    elif keys:
        hint = f"closest keys: {', '.join(repr(k) for k in closest_keys(typed, keys, cutoff=0.0, n=3))}; "
    else:
        return f"{cls.__name__} has no keys"
    command = _listing_command(ctx.root or cls, ctx.key_prefix.rstrip("."))
    if command:
        return hint + f"`{command}` lists every key"
    if len(keys) <= 12:
        return hint + f"valid keys: {', '.join(keys)}"
    return hint + f"valid keys: {', '.join(keys[:12])}, ... ({len(keys)} in all)"


def _or(names: list[str]) -> str:
    quoted = [repr(n) for n in names]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def closest_keys(typed: str, keys: Iterable[str], n: int = 5, cutoff: float = 0.7) -> list[str]:
    """Up to `n` of `keys` closest to `typed`, best first. A flat key also matches the same name inside a section
    (`iterations` -> `calibration.iterations`), so a key set at the wrong level finds its section; a dotted key
    needs its last part to match too (`photometrc.blur_px` -> `photometric.blur_px`, not `photometric.lr`)."""
    leaf = typed.rsplit(".", 1)[-1]

    def ratio(a: str, b: str) -> float:
        return difflib.SequenceMatcher(None, a, b).ratio()

    def score(key: str) -> float:
        whole, key_leaf = ratio(typed, key), key.rsplit(".", 1)[-1]
        if "." in typed:
            return (whole + ratio(leaf, key_leaf)) / 2
        if "." in key:
            return max(whole, ratio(leaf, key_leaf) - 0.05)
        return whole

    scored = sorted(((score(k), i, k) for i, k in enumerate(keys)), key=lambda s: (-s[0], s[1]))
    return [k for s, _, k in scored if s >= cutoff][:n]


def _listing_command(cls: type, prefer: str = "") -> str | None:
    """`drivepose plugins show KIND NAME` of the (already imported) plugin whose Config is `cls`, if any."""
    from .errors import DriveposeError

    try:
        from .plugins import list_plugins

        infos = list_plugins()
    except DriveposeError:
        return None
    owners = []
    for info in infos:
        module_name, _, attr = info.target.partition(":")
        target: Any = sys.modules.get(module_name)
        for part in attr.split(".") if target is not None and attr else ():
            target = getattr(target, part, None)
        if target is not None and getattr(target, "Config", None) is cls:
            owners.append(info)
    if not owners:
        return None
    owner = next((o for o in owners if o.name == prefer), owners[0])
    return f"drivepose plugins show {owner.kind} {owner.name}"


def override_prefix_fix(text: str, kind: str, names: Iterable[str]) -> str:
    """The fix of an override `KEY=VALUE` that lacks its `NAME.` prefix (a metric's `--set`): the real keys of the
    plugins `names` of `kind` closest to KEY (`did you mean --set reprojection.max_features=1?`), else an example
    built from a real key, and the command that lists a plugin's keys."""
    from .errors import DriveposeError
    from .plugins import load_plugin

    key, _, value = text.partition("=")
    value = value or "VALUE"
    keys, example = [], None
    for name in names:
        try:
            fields = describe_config(load_plugin(kind, name, requirements=False).Config)
        except DriveposeError:
            continue
        keys.extend(f"{name}.{f.name}" for f in fields)
        if example is None and fields:
            example = f"{name}.{fields[0].name}={_yaml_text(fields[0].default)}"
    listing = f"`drivepose plugins show {kind} NAME` lists a {kind}'s keys"
    close = closest_keys(key.strip(), keys, n=3)
    if close:
        return f"did you mean {' or '.join(f'--set {k}={value}' for k in close)}? {listing}"
    return f"write {kind.upper()}.KEY=VALUE" + (f", e.g. --set {example}" if example else "") + f"; {listing}"


def _yaml_text(value: Any) -> str:
    import yaml

    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return _MISSING


def _build(cls: type, data: dict, path: str, ctx: _Context) -> Any:
    types_ = field_types(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, v in data.items():
        key = str(key)
        if key not in fields:
            raise _unknown_key(cls, key, path, ctx)
        if not fields[key].init:
            raise ConfigError(f"config key {key!r} of {cls.__name__} cannot be set", ctx.where(path))
        full = f"{path}.{key}" if path else key
        tp = types_[key]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp) and isinstance(v, dict):
            # A partial mapping keeps the other fields of the field's own default (not only the class defaults).
            default = _default_of(fields[key])
            if dataclasses.is_dataclass(default) and not isinstance(default, type):
                v = {**config_to_dict(default), **v}
        try:
            kwargs[key] = _coerce(v, tp, full, ctx)
        except _Mismatch as e:
            raise ConfigError(f"invalid value for {ctx.name(full)!r}: {e}", ctx.where(full),
                              f"{ctx.name(full)} takes {type_name(tp)}") from None
    missing = [n for n, f in fields.items() if f.init and n not in kwargs and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        full = f"{path}.{missing[0]}" if path else missing[0]
        raise ConfigError(f"config key {ctx.name(full)!r} of {cls.__name__} is required", ctx.where(path),
                          f"set it with --set {ctx.name(full)}=VALUE or in the config file")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:  # __post_init__ validation of the plugin
        raise ConfigError(f"invalid {cls.__name__} config: {e}", ctx.where(path)) from None


# --- public API -------------------------------------------------------------------------------------------
def read_config_file(config_file: Path) -> dict:
    """The config mapping of a YAML file (the `config:` part of a file written by `save_config`)."""
    import yaml

    config_file = Path(config_file)
    if not config_file.is_file():
        raise ConfigError("config file does not exist", str(config_file), "check the path given to --config")
    try:
        data = yaml.safe_load(config_file.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{config_file}:{mark.line + 1}" if mark is not None else str(config_file)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"invalid YAML: {problem}", where, "fix the syntax") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"not a text file ({e})", str(config_file)) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"a config file must hold a mapping of keys, got a {type(data).__name__}",
                          str(config_file), "write `key: value` lines")
    if "drivepose_version" in data and isinstance(data.get("config"), dict):
        return data["config"]
    return data


def parse_override(text: str) -> tuple[list[str], _Raw]:
    """`a.b=c` -> (['a', 'b'], value)."""
    import yaml

    if "=" not in text:
        raise ConfigError(f"override {text!r} is not KEY=VALUE", f"--set {text}", "write e.g. --set lr=0.01")
    key, value = text.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError(f"override {text!r} has an empty key", f"--set {text}", "write e.g. --set optim.lr=0.01")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        parsed = _MISSING
    return parts, _Raw(value, parsed)


def apply_overrides(data: dict, overrides: Iterable[str]) -> tuple[dict, set[str]]:
    """A copy of `data` with each `a.b=c` set (nested mappings created as needed); also the overridden keys."""
    out = _deep_copy(data)
    overridden: set[str] = set()
    for text in overrides:
        parts, raw = parse_override(text)
        node = out
        for p in parts[:-1]:
            child = node.get(p)
            if isinstance(child, _Raw) and isinstance(child.parsed, dict):  # `--set a={b: 1} --set a.c=2`
                child = dict(child.parsed)
            if not isinstance(child, dict):  # a mapping replaces a scalar set before
                child = {}
            node[p] = child
            node = child
        node[parts[-1]] = raw
        overridden.add(".".join(parts))
    return out, overridden


def _deep_copy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d


def unflatten(settings: dict[str, Any]) -> dict[str, Any]:
    """Dotted keys as nested mappings: `{"photometric.blur_px": [2, 1], "seed": 3}` ->
    `{"photometric": {"blur_px": [2, 1]}, "seed": 3}` (what `build_config` reads)."""
    out: dict[str, Any] = {}
    for key, value in settings.items():
        *sections, name = str(key).split(".")
        node = out
        for section in sections:
            node = node.setdefault(section, {})
            if not isinstance(node, dict):
                raise ConfigError(f"config key {key!r} sets a field inside {section!r}, which is set to a value",
                                  "config", f"set either {section} or its fields")
        node[name] = value
    return out


def build_config(cls: type, data: dict | None = None, overrides: Iterable[str] = (),
                 source: Path | str | None = None, key_prefix: str = "") -> Any:
    """An instance of dataclass `cls` from a mapping plus `key=value` overrides; `source` names where data came from.

    `key_prefix` is what the user wrote before these keys (a metric's name: `--set reprojection.max_features=...`
    arrives here as `max_features=...`): messages name the keys with it."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ConfigError(f"{cls!r} is not a dataclass", "plugin Config", "decorate Config with @dataclass")
    merged, overridden = apply_overrides(data or {}, overrides)
    prefix = f"{key_prefix.rstrip('.')}." if key_prefix else ""
    ctx = _Context(Path(source) if source is not None else None, overridden, cls, prefix)
    # Dataclass-valued defaults are merged: `--set schedule.warmup=5` keeps the other schedule fields.
    return _build(cls, merged, "", ctx)


def load_config(cls: type, config_file: Path | str | None = None, overrides: Iterable[str] = ()) -> Any:
    """An instance of dataclass `cls`: defaults, then `config_file` (YAML), then `--set a.b=c` overrides."""
    data = read_config_file(Path(config_file)) if config_file is not None else {}
    return build_config(cls, data, overrides, config_file)


def config_to_dict(instance: Any) -> dict[str, Any]:
    """Plain YAML/JSON-ready dict of a config dataclass (tuples -> lists, paths -> str, enums -> values)."""
    if not dataclasses.is_dataclass(instance) or isinstance(instance, type):
        raise ConfigError(f"{instance!r} is not a dataclass instance", "config")
    return {f.name: _to_plain(getattr(instance, f.name)) for f in dataclasses.fields(instance)}


def _to_plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return config_to_dict(x)
    if isinstance(x, enum.Enum):
        return _to_plain(x.value)
    if isinstance(x, PurePath):
        return str(x)
    if isinstance(x, dict):
        return {str(_to_plain(k)): _to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [_to_plain(v) for v in (sorted(x) if isinstance(x, (set, frozenset)) else x)]
    if isinstance(x, (bool, int, float, str)) or x is None:
        return x
    if hasattr(x, "item") and callable(x.item):  # numpy scalar
        return x.item()
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


EXECUTION_FIELDS_ATTRIBUTE = "EXECUTION_FIELDS"


def execution_fields(config: Any) -> tuple[str, ...]:
    """Fields of a config dataclass (instance or class) that change how a result is computed, not the result:
    threads, logging and checkpoint intervals. A Config names them in a class attribute
    `EXECUTION_FIELDS: ClassVar[tuple[str, ...]]` (inherited); cache keys of results leave them out."""
    cls = config if isinstance(config, type) else type(config)
    names = tuple(getattr(cls, EXECUTION_FIELDS_ATTRIBUTE, ()) or ())
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"{cls.__name__}.{EXECUTION_FIELDS_ATTRIBUTE} names {unknown[0]!r}, which is not a field",
                          f"{cls.__module__}.{cls.__qualname__}", "name fields of the dataclass")
    return names


def result_config_dict(instance: Any) -> dict[str, Any]:
    """`config_to_dict` without the execution fields: what a cached result of this config depends on."""
    skip = set(execution_fields(instance))
    return {k: v for k, v in config_to_dict(instance).items() if k not in skip}


def config_hash(instance_or_dict: Any, length: int = 12) -> str:
    """A short stable hash of a config's values as saved (key order does not matter): `drivepose.hashing`."""
    from .hashing import content_hash

    d = instance_or_dict if isinstance(instance_or_dict, dict) else config_to_dict(instance_or_dict)
    return content_hash(_to_plain(d), length=length)


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The commit of the drivepose source checkout (`git rev-parse HEAD` in the package dir), or None."""
    package_dir = Path(__file__).resolve().parent
    try:
        top = subprocess.run(["git", "-C", str(package_dir), "rev-parse", "--show-toplevel", "HEAD"],
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if top.returncode != 0:
        return None
    lines = top.stdout.split()
    if len(lines) != 2:
        return None
    # Only a checkout of drivepose itself counts, not some other repository the package is installed inside.
    if (Path(lines[0]) / "drivepose").resolve() != package_dir:
        return None
    return lines[1]


def save_config(instance: Any, path: Path | str, extra: dict[str, Any] | None = None) -> Path:
    """Write `instance` as plain YAML (atomically) with the drivepose version, git commit and `extra` keys."""
    import yaml

    from . import __version__
    from .atomic import write_text

    doc: dict[str, Any] = {"drivepose_version": __version__, "git_commit": git_commit()}
    doc.update(_to_plain(extra or {}))
    doc["config"] = config_to_dict(instance)
    path = Path(path)
    write_text(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, allow_unicode=True))
    return path


# --- description (for `drivepose plugins show`) ------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FieldInfo:
    name: str  # dotted for nested dataclasses
    type: str
    default: Any
    help: str | None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _field_docs(cls: type) -> dict[str, str]:
    """Help of each field of a dataclass, its base classes' included: the attribute docstring under a field, else
    its trailing `# comment`, else the block of `# comment` lines right above it (a subclass's text wins)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            docs.update(_own_field_docs(klass))
    return docs


@functools.cache
def _own_field_docs(cls: type) -> dict[str, str]:
    """The help texts written in the class body of `cls` itself."""
    import ast
    import inspect
    import io
    import textwrap
    import tokenize

    try:
        source = textwrap.dedent(inspect.getsource(cls))
        tree = ast.parse(source)
    except (OSError, TypeError, SyntaxError):
        return {}
    if not tree.body or not isinstance(tree.body[0], ast.ClassDef):
        return {}
    comments: dict[int, str] = {}  # line -> comment text
    code_lines: set[int] = set()  # lines holding code (a comment there trails code)
    try:
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                comments[tok.start[0]] = tok.string.lstrip("#").strip()
            elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
                code_lines.update(range(tok.start[0], tok.end[0] + 1))
    except (tokenize.TokenError, IndentationError):
        pass
    docs = {}
    body = tree.body[0].body
    for i, node in enumerate(body):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        name = node.target.id
        nxt = body[i + 1] if i + 1 < len(body) else None
        if isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant) and \
                isinstance(nxt.value.value, str):
            docs[name] = inspect.cleandoc(nxt.value.value)
        elif node.end_lineno in comments:
            docs[name] = comments[node.end_lineno]
        else:
            above, line = [], node.lineno - 1
            while line in comments and line not in code_lines:
                above.insert(0, comments[line])
                line -= 1
            if above:
                docs[name] = " ".join(above)
    return docs


def describe_config(cls: type, prefix: str = "", defaults: Any = None) -> list[FieldInfo]:
    """Each field of dataclass `cls` (nested dataclasses flattened to dotted names) with type, default and help."""
    out = []
    docs = _field_docs(cls)
    types_ = field_types(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = types_[f.name]
        default = getattr(defaults, f.name) if defaults is not None else _default_of(f)
        help_ = f.metadata.get("help") or f.metadata.get("doc") or docs.get(f.name)
        name = f"{prefix}{f.name}"
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            nested = default if isinstance(default, tp) else None
            out.extend(describe_config(tp, prefix=f"{name}.", defaults=nested))
            continue
        out.append(FieldInfo(name, type_name(tp), "(required)" if default is _MISSING else _to_plain(default), help_))
    return out


__all__ = ["load_config", "build_config", "unflatten", "read_config_file", "parse_override", "apply_overrides",
           "config_to_dict", "config_hash", "execution_fields", "result_config_dict", "save_config", "git_commit",
           "describe_config", "FieldInfo", "field_types", "type_name", "closest_keys", "override_prefix_fix"]
