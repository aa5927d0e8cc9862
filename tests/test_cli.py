"""End-to-end CLI: convert synthetic tiny -> info -> compare gives back the injected perturbation; error contract."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivepose.cli.main import main
from drivepose.geometry import se3


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "drivepose.cli.main", *args], capture_output=True, text=True,
                          env={**os.environ, "DRIVEPOSE_PROGRESS": "never", **(env or {})}, timeout=300)


@pytest.fixture(scope="module")
def cli_scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "tiny"
    r = run_cli("convert", "synthetic", "--out", str(out), "--preset", "tiny", "--seed", "3", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["scene"] == str(out) and set(summary["pose_sets"]) >= {"original", "ground_truth"}
    return out


def test_info_json_lists_sensors_pose_sets_subsequences(cli_scene):
    r = run_cli("info", str(cli_scene), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    kinds = [s["kind"] for s in info["sensors"].values()]
    assert kinds.count("camera") >= 3 and kinds.count("lidar") == 1
    assert info["sensors"][info["reference_sensor"]]["kind"] == "lidar"
    assert {"original", "ground_truth"} <= set(info["pose_sets"])
    assert len(info["subsequences"]) >= 1
    assert all(s["frames"] > 0 for s in info["sensors"].values())


def test_info_human_output(cli_scene):
    r = run_cli("info", str(cli_scene))
    assert r.returncode == 0 and "cam_front" in r.stdout and "ground_truth" in r.stdout


def test_compare_gives_back_injected_perturbation(cli_scene):
    r = run_cli("compare", str(cli_scene), "--poses", "original", "--reference", "ground_truth", "--json")
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    injected = json.loads((cli_scene / "scene.json").read_text())["metadata"]["synthetic"]["perturbation"]
    for sensor, err in result["extrinsics"].items():
        if sensor in injected["extrinsics"]:
            delta = np.asarray(injected["extrinsics"][sensor]["T_delta"])
            rot, trans = se3.relative_error(delta, np.eye(4))
            assert err["rotation_deg"] == pytest.approx(float(rot), abs=1e-6)
            assert err["translation_m"] == pytest.approx(float(trans), abs=1e-6)
            assert err["rotation_deg"] == pytest.approx(2.0, abs=1e-6)
            assert err["translation_m"] == pytest.approx(0.2, abs=1e-6)
        else:  # the reference sensor is not perturbed
            assert err["rotation_deg"] < 1e-9 and err["translation_m"] < 1e-9
    # The trajectory error is the injected drift + jitter (no rotation drift by default): ATE comes back exactly.
    assert injected["trajectory"]["rotation_drift_max_deg"] == 0.0
    per_frame = np.load(cli_scene / injected["trajectory"]["per_frame"])
    offsets = np.linalg.norm(per_frame["drift_m"] + per_frame["jitter_m"], axis=1)
    assert result["trajectory"]["frames"] == len(offsets)
    assert result["trajectory"]["ate_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(offsets**2))), abs=1e-6)
    assert result["trajectory"]["ate_max_m"] == pytest.approx(float(offsets.max()), abs=1e-6)


def test_compare_human_output(cli_scene):
    r = run_cli("compare", str(cli_scene), "--poses", "original")
    assert r.returncode == 0 and "ATE" in r.stdout


def test_missing_scene_is_one_line_exit_1(tmp_path):
    r = run_cli("info", str(tmp_path / "nope"))
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "nope" in lines[0] and "fix:" in lines[0]


def test_unknown_pose_set_names_the_choices(cli_scene):
    r = run_cli("compare", str(cli_scene), "--poses", "nope")
    assert r.returncode == 1 and "original" in r.stderr


def test_usage_error_exit_2(cli_scene):
    assert run_cli("compare", str(cli_scene)).returncode == 2  # --poses missing
    assert run_cli("no-such-command").returncode == 2


def test_convert_refuses_existing_output(cli_scene):
    r = run_cli("convert", "synthetic", "--out", str(cli_scene), "--preset", "tiny")
    assert r.returncode == 1 and "--overwrite" in r.stderr


def test_convert_unknown_option_is_a_clear_error(tmp_path):
    r = run_cli("convert", "synthetic", "--out", str(tmp_path / "x"), "--presett", "tiny")
    assert r.returncode in (1, 2) and "preset" in r.stderr
    assert not (tmp_path / "x").exists()


def test_unexpected_error_prints_log_path(tmp_path, monkeypatch, capsys):
    import drivepose.cli.info as info_module

    def boom(*a, **k):
        raise RuntimeError("kaboom")

    monkeypatch.setattr("drivepose.scene_summary.summarize", boom)
    monkeypatch.setenv("DRIVEPOSE_LOG_DIR", str(tmp_path / "logs"))
    scene_dir = tmp_path / "s"
    from scene_helpers import make_scene  # tests/scene_helpers.py

    make_scene(scene_dir)
    assert info_module  # imported so the monkeypatched module is the one used
    rc = main(["info", str(scene_dir)])
    err = capsys.readouterr().err
    assert rc == 1 and "kaboom" in err and "traceback:" in err
    logs = list((tmp_path / "logs").glob("*.log"))
    assert len(logs) == 1 and "RuntimeError" in logs[0].read_text()
