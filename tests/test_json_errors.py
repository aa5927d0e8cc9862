"""Under `--json` a failure is one JSON document on stdout, `{"error": {type, message, where, fix}}`, with the exit
code of the plain output: 1 for a DriveposeError, 2 for a usage error, 1 for an unexpected error (plus its log)."""
from __future__ import annotations

import json

from scene_helpers import make_scene

from drivepose.cli.main import main


def json_error(capsys) -> dict:
    out = capsys.readouterr()
    assert out.err == ""
    return json.loads(out.out)["error"]


def test_a_drivepose_error_is_a_json_document_exit_1(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope"), "--json"]) == 1
    error = json_error(capsys)
    assert error["type"] == "SceneFormatError" and error["message"] == "scene directory does not exist"
    assert error["where"] == str(tmp_path / "nope") and error["fix"]


def test_a_usage_error_is_a_json_document_exit_2(tmp_path, capsys):
    assert main(["optimize", str(tmp_path), "--json"]) == 2  # --method missing
    error = json_error(capsys)
    assert error["type"] == "MissingParameter" and "--method" in error["message"]
    assert error["where"] == "drivepose optimize --method" and error["fix"] == "see `drivepose optimize --help`"
    assert main(["info", str(tmp_path), "--bogus", "--json"]) == 2
    assert json_error(capsys)["type"] == "NoSuchOption"


def test_an_unexpected_error_is_a_json_document_with_its_log(tmp_path, monkeypatch, capsys):
    def boom(*args, **kwargs):
        raise RuntimeError("kaboom")

    monkeypatch.setattr("drivepose.scene_summary.summarize", boom)
    monkeypatch.setenv("DRIVEPOSE_LOG_DIR", str(tmp_path / "logs"))
    assert main(["info", str(make_scene(tmp_path / "s")), "--json"]) == 1
    error = json_error(capsys)
    assert error["type"] == "RuntimeError" and error["message"] == "kaboom" and "in boom" in error["where"]
    assert "--debug" in error["fix"] and "RuntimeError: kaboom" in open(error["log"]).read()


def test_without_json_errors_stay_on_stderr(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope")]) == 1
    out = capsys.readouterr()
    assert out.out == "" and out.err.startswith("error: scene directory does not exist")
