"""Hints in error messages name real keys, keep what the user typed, and stay short."""
from __future__ import annotations

import re

import pytest
from scene_helpers import make_scene

from drivepose.cli.main import main
from drivepose.config import build_config, describe_config, override_prefix_fix
from drivepose.errors import ConfigError
from drivepose.plugins import load_plugin

EVALUATED = ["reprojection", "track-length"]


def metric_keys(name: str) -> set[str]:
    return {f.name for f in describe_config(load_plugin("metric", name, requirements=False).Config)}


def test_a_metric_override_without_its_metric_gets_an_example_with_a_real_key():
    fix = override_prefix_fix("nope=1", "metric", EVALUATED)
    example = re.search(r"--set ([\w-]+)\.(\w+)=", fix)
    assert example and example[1] in EVALUATED and example[2] in metric_keys(example[1])
    assert "drivepose plugins show metric NAME" in fix


def test_a_metric_override_without_its_metric_suggests_the_prefixed_key():
    fix = override_prefix_fix("max_features=1", "metric", EVALUATED)
    assert fix.startswith("did you mean --set reprojection.max_features=1")


def test_an_unknown_metric_key_keeps_its_metric_prefix():
    cls = load_plugin("metric", "reprojection", requirements=False).Config
    with pytest.raises(ConfigError) as e:
        build_config(cls, {}, ["nope=1"], None, key_prefix="reprojection")  # how `--set reprojection.nope=1` arrives
    assert e.value.where == "--set reprojection.nope" and "'reprojection.nope'" in e.value.what
    with pytest.raises(ConfigError) as e:
        build_config(cls, {}, ["max_features=many"], None, key_prefix="reprojection")
    assert e.value.where == "--set reprojection.max_features"


def test_info_on_a_file_says_which_directory_to_pass(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    assert main(["info", str(scene / "scene.json")]) == 1
    err = capsys.readouterr().err
    assert "is a file, not a scene directory" in err and f"drivepose info {scene}" in err
    assert "does not exist" not in err


def test_an_unknown_key_gives_the_closest_keys_and_the_listing_command(tmp_path, capsys):
    assert main(["convert", "synthetic", "--out", str(tmp_path / "s"), "--set", "presett=tiny"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err) < 300 and err.count("\n") == 0
    assert "did you mean 'preset'" in err and "`drivepose plugins show adapter synthetic` lists every key" in err
    assert not (tmp_path / "s").exists()


def test_a_flat_key_finds_its_section():
    cls = load_plugin("optimizer", "moisst", requirements=False).Config
    with pytest.raises(ConfigError) as e:
        build_config(cls, {}, ["iterations=5"])
    fix = e.value.fix
    assert "'calibration.iterations'" in fix and "'trajectory.iterations'" in fix and len(fix) < 300
    assert "drivepose plugins show optimizer moisst" in fix
