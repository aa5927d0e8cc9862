"""Plugin configs: YAML + `--set` overrides, type checking, unknown keys, saving (drivepose.config)."""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import pytest
import yaml

from drivepose import __version__
from drivepose.config import (
    build_config,
    config_hash,
    config_to_dict,
    describe_config,
    git_commit,
    load_config,
    save_config,
)
from drivepose.errors import ConfigError


class Mode(enum.Enum):
    FAST = "fast"
    GOOD = "good"


@dataclass
class Schedule:
    warmup: int = 100
    """Iterations before poses are optimized."""
    decay: float = 0.5  # learning-rate decay


@dataclass
class Config:
    lr: float = 1e-3  # learning rate
    iterations: int = 1000
    device: Literal["auto", "cpu", "cuda"] = "auto"
    name: str = "run"
    enabled: bool = True
    max_points: int | None = None
    image_size: tuple[int, int] = (96, 64)
    sensors: list[str] = field(default_factory=list)
    weights: dict[str, float] = field(default_factory=dict)
    output: Path | None = None
    mode: Mode = Mode.FAST
    schedule: Schedule = field(default_factory=lambda: Schedule(warmup=10))


def test_defaults_without_file_or_overrides():
    assert load_config(Config, None, []) == Config()


def test_overrides_are_parsed_as_yaml_and_coerced():
    c = load_config(Config, None, ["lr=0.5", "iterations=3", "device=cuda", "enabled=false", "max_points=1000",
                                   "image_size=[32, 24]", "sensors=[cam_front, lidar]", "weights={rgb: 1, depth: 0.1}",
                                   "output=/tmp/out", "mode=good", "schedule.decay=0.1"])
    assert c.lr == 0.5 and isinstance(c.lr, float)
    assert c.iterations == 3 and c.device == "cuda" and c.enabled is False and c.max_points == 1000
    assert c.image_size == (32, 24) and c.sensors == ["cam_front", "lidar"]
    assert c.weights == {"rgb": 1.0, "depth": 0.1} and isinstance(c.weights["rgb"], float)
    assert c.output == Path("/tmp/out") and c.mode is Mode.GOOD
    # a partial nested override keeps the other fields of the field's own default (warmup=10, not 100)
    assert c.schedule == Schedule(warmup=10, decay=0.1)


def test_int_accepted_for_float_and_exponent_without_dot():
    assert load_config(Config, None, ["lr=1"]).lr == 1.0
    assert load_config(Config, None, ["lr=1e-4"]).lr == 1e-4  # YAML 1.1 reads this as a string
    assert load_config(Config, None, ["iterations=5.0"]).iterations == 5


def test_string_fields_keep_the_text_as_typed():
    assert load_config(Config, None, ["name=001"]).name == "001"
    assert load_config(Config, None, ["name=yes"]).name == "yes"
    assert load_config(Config, None, ["name=a=b"]).name == "a=b"
    assert load_config(Config, None, ["max_points=null"]).max_points is None


def test_file_then_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("lr: 0.02\niterations: 50\nschedule:\n  warmup: 7\n")
    c = load_config(Config, f, ["iterations=60"])
    assert (c.lr, c.iterations, c.schedule) == (0.02, 60, Schedule(warmup=7, decay=0.5))
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config(Config, empty, []) == Config()


@pytest.mark.parametrize("override, message", [
    ("lr=fast", "invalid value for 'lr': expected a number"),
    ("iterations=2.5", "expected an integer"),
    ("enabled=2", "expected true or false"),
    ("device=gpu", "expected one of 'auto', 'cpu', 'cuda'"),
    ("image_size=[1, 2, 3]", "expected 2 items"),
    ("sensors=cam", "expected a list"),
    ("mode=slow", "expected one of 'fast', 'good'"),
    ("schedule=3", "expected a mapping of Schedule fields"),
    ("lr", "is not KEY=VALUE"),
    ("=3", "empty key"),
])
def test_invalid_overrides(override, message):
    with pytest.raises(ConfigError, match=message) as e:
        load_config(Config, None, [override])
    assert "--set" in str(e.value)


def test_unknown_keys_name_the_key_close_matches_and_file(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(Config, None, ["lrr=0.1"])
    text = str(e.value)
    assert "unknown config key 'lrr'" in text and "did you mean 'lr'" in text and "--set lrr" in text
    with pytest.raises(ConfigError, match="unknown config key 'schedule.warmpu'.*did you mean 'warmup'"):
        load_config(Config, None, ["schedule.warmpu=1"])
    f = tmp_path / "c.yaml"
    f.write_text("iteration: 5\n")
    with pytest.raises(ConfigError) as e:
        load_config(Config, f, [])
    text = str(e.value)
    assert "'iteration'" in text and "did you mean 'iterations'" in text and str(f) in text


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Config, tmp_path / "missing.yaml", [])
    f = tmp_path / "bad.yaml"
    f.write_text("lr: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML") as e:
        load_config(Config, f, [])
    assert str(f) in str(e.value)
    f.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(Config, f, [])
    f.write_text("lr: big\n")
    with pytest.raises(ConfigError, match=f"{f.name}: lr"):
        load_config(Config, f, [])


def test_required_fields_and_post_init_validation():
    @dataclass
    class Strict:
        path: str
        k: int = 1

        def __post_init__(self):
            if self.k < 0:
                raise ValueError("k must be >= 0")

    with pytest.raises(ConfigError, match="'path' of Strict is required"):
        build_config(Strict, {})
    assert build_config(Strict, {"path": "x"}, ["k=2"]) == Strict("x", 2)
    with pytest.raises(ConfigError, match="k must be >= 0"):
        build_config(Strict, {"path": "x"}, ["k=-1"])


def test_config_to_dict_is_plain_and_round_trips(tmp_path):
    c = load_config(Config, None, ["image_size=[3, 4]", "output=/x", "mode=good", "sensors=[a]"])
    d = config_to_dict(c)
    assert d["image_size"] == [3, 4] and d["output"] == "/x" and d["mode"] == "good"
    assert d["schedule"] == {"warmup": 10, "decay": 0.5}
    assert yaml.safe_load(yaml.safe_dump(d)) == d
    assert build_config(Config, d) == c


def test_save_config_writes_version_commit_and_extra_and_loads_back(tmp_path):
    c = load_config(Config, None, ["lr=0.25", "name=001"])
    path = save_config(c, tmp_path / "run" / "config.yaml", extra={"method": "moisst", "scene": Path("/s")})
    doc = yaml.safe_load(path.read_text())
    assert doc["drivepose_version"] == __version__ and "git_commit" in doc
    assert doc["method"] == "moisst" and doc["scene"] == "/s"
    assert doc["config"]["lr"] == 0.25 and doc["config"]["name"] == "001"
    assert load_config(Config, path, []) == c  # a saved config is a valid --config file
    assert not list(path.parent.glob(".*tmp"))  # written atomically, no temp file left


def test_git_commit_is_a_hash_or_none():
    commit = git_commit()
    assert commit is None or (len(commit) == 40 and int(commit, 16) >= 0)


def test_config_hash_depends_on_values_only():
    a = load_config(Config, None, ["lr=0.1"])
    assert config_hash(a) == config_hash(load_config(Config, None, ["lr=0.1"]))
    assert config_hash(a) != config_hash(Config())
    assert config_hash({"b": 1, "a": 2}) == config_hash({"a": 2, "b": 1})


def test_describe_config_reads_types_defaults_and_docs():
    fields = {f.name: f for f in describe_config(Config)}
    assert fields["lr"].type == "float" and fields["lr"].default == 1e-3 and fields["lr"].help == "learning rate"
    assert fields["device"].type == "'auto' | 'cpu' | 'cuda'"
    assert fields["max_points"].type == "int | None"
    assert fields["schedule.warmup"].default == 10
    assert fields["schedule.warmup"].help == "Iterations before poses are optimized."
    assert fields["schedule.decay"].help == "learning-rate decay"


def test_config_defined_inside_a_function_with_string_annotations():
    @dataclass
    class Local:
        n: "int" = 2  # noqa: UP037 - quoted on purpose: the test is about string annotations
        s: "list[float]" = field(default_factory=list)  # noqa: UP037

    assert build_config(Local, {}, ["n=4", "s=[1, 2.5]"]) == Local(4, [1.0, 2.5])


def test_untyped_mappings_from_dotted_overrides_hold_parsed_values():
    @dataclass
    class Free:
        options: dict[str, Any] = field(default_factory=dict)

    c = build_config(Free, {}, ["options.mapping.max_points=5", "options.name=abc", "options.flags=[1, x]"])
    assert c.options == {"mapping": {"max_points": 5}, "name": "abc", "flags": [1, "x"]}


def test_execution_fields_are_left_out_of_the_result_config():
    from drivepose.config import execution_fields, result_config_dict

    @dataclass
    class Threaded:
        size: int = 3
        threads: int = -1
        EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("threads",)

    @dataclass
    class Child(Threaded):
        extra: float = 0.5

    assert execution_fields(Threaded) == execution_fields(Child()) == ("threads",)  # inherited
    assert result_config_dict(Child(threads=8)) == {"size": 3, "extra": 0.5}
    assert config_hash(result_config_dict(Threaded(threads=1))) == config_hash(result_config_dict(Threaded(threads=8)))
    assert config_hash(result_config_dict(Threaded(size=4))) != config_hash(result_config_dict(Threaded()))
    assert execution_fields(Schedule) == ()

    @dataclass
    class Wrong:
        size: int = 3
        EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("thread",)

    with pytest.raises(ConfigError, match="'thread', which is not a field"):
        execution_fields(Wrong)
