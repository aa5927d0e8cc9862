"""`drivepose plugins show` documents every config field of every built-in plugin, inherited and nested ones
included (the help comes from the field's trailing comment, the comment lines above it, or a docstring)."""
import json

import pytest

from drivepose.cli.main import main
from drivepose.plugins import plugin_names


@pytest.mark.parametrize("kind", ["adapter", "optimizer", "metric"])
def test_every_config_field_of_every_builtin_plugin_has_help(kind, capsys):
    for name in plugin_names(kind):
        assert main(["plugins", "show", kind, name, "--json"]) == 0
        fields = json.loads(capsys.readouterr().out)["config"]
        assert fields, (kind, name)
        assert [f["name"] for f in fields if not f["help"]] == [], (kind, name)


def test_sections_of_the_two_stage_config_are_dotted_keys(capsys):
    assert main(["plugins", "show", "optimizer", "soac", "--json"]) == 0
    names = {f["name"] for f in json.loads(capsys.readouterr().out)["config"]}
    assert {"photometric.blur_px", "refine.trajectory_lr", "acceptance.min_z", "overlap.weight", "device"} <= names
    assert "photometric_blur_px" not in names
