"""`drivepose plot`: one panel per pose set with the projected points, the error curves against a reference, the
files it writes (on the tiny synthetic scene), frame selection and the one-line error without matplotlib."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from PIL import Image
from viz_scene import posed_scene

from drivepose import open_scene
from drivepose.cli.main import main
from drivepose.errors import DriveposeError
from drivepose.viz.plot import select_frames


def by_pixel(uv):
    uv = np.asarray(uv)
    return uv[np.lexsort((np.round(uv[:, 1], 2), np.round(uv[:, 0], 2)))]


def test_select_frames():
    assert select_frames(15, None) == [0, 7, 14]
    assert select_frames(2, None) == [0, 1]
    assert select_frames(15, "3,1,3") == [3, 1]
    assert select_frames(15, "10:") == [10, 11, 12, 13, 14]
    assert select_frames(15, "::5") == [0, 5, 10]
    for bad in ("15", "a,b", "1:2:3:4", "20:"):
        with pytest.raises(DriveposeError) as e:
            select_frames(15, bad)
        assert e.value.where == "--frames" and e.value.fix


def test_one_panel_per_pose_set_shows_the_projected_points(tmp_path):
    pytest.importorskip("matplotlib")
    from drivepose.viz.plot import draw_overlay

    path, truth = posed_scene(tmp_path / "scene", masks=True)
    scene = open_scene(path)
    names = ["original", "ground_truth", "perturbed"]
    fig, info = draw_overlay(scene, [scene.pose_set(n) for n in names], "cam_0", 1, "lidar",
                             reference=scene.pose_set("ground_truth"))
    panels, colorbar = fig.axes[:3], fig.axes[3:]
    assert len(fig.axes) == 4 and len(colorbar) == 1
    assert [ax.get_title(loc="left").split(":")[0] for ax in panels] == names
    uv_true, _ = truth[1]
    mask = scene.load_mask("cam_0", 1)
    on_static = ~mask[np.rint(uv_true[:, 1]).astype(int), np.rint(uv_true[:, 0]).astype(int)]
    assert 0 < on_static.sum() < len(uv_true)  # the mask hides some of the points
    drawn = panels[1].collections[0].get_offsets()
    assert len(drawn) == info["points"]["ground_truth"] == on_static.sum()
    np.testing.assert_allclose(by_pixel(drawn), by_pixel(uv_true[on_static]), atol=1e-3)  # the true pixels
    moved = panels[2].collections[0].get_offsets()
    assert np.abs(np.sort(moved[:, 0]) - np.sort(drawn[:, 0])).max() > 0.5  # the perturbed panel differs
    err = info["errors"]["perturbed"]
    assert err["rotation_deg"] == pytest.approx(0.5, abs=1e-6) and err["translation_m"] == pytest.approx(0.05)
    assert "0.50°, 5.0 cm" in panels[2].get_title(loc="left")


def test_plot_cli_writes_a_png_per_frame_and_the_error_curves_on_the_tiny_synthetic_scene(tiny_scene_master,
                                                                                           tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "plots"
    assert main(["plot", str(tiny_scene_master), "--poses", "original,ground_truth", "--reference", "ground_truth",
                 "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    camera = open_scene(tiny_scene_master).cameras()[0]
    n = len(open_scene(tiny_scene_master).frames(camera))
    assert doc["camera"] == camera and [f["index"] for f in doc["frames"]] == [0, (n - 1) // 2, n - 1]
    expected = [str(out / f"{camera}-{i:06d}.png") for i in (0, (n - 1) // 2, n - 1)] + [
        str(out / f"{camera}-errors.png")]
    assert doc["files"] == expected and sorted(p.name for p in out.iterdir()) == sorted(
        p.rsplit("/", 1)[1] for p in expected)  # no temporary file left
    for f in doc["frames"]:
        assert f["points"]["original"] > 100 and f["points"]["ground_truth"] > 100
        assert f["errors"]["original"]["rotation_deg"] == pytest.approx(2.0, abs=1e-6)  # the injected error
    assert doc["errors"]["pose_sets"]["original"]["frames"] == n
    two = Image.open(expected[0]).size
    assert main(["plot", str(tiny_scene_master), "--poses", "original", "--frames", "0", "--out",
                 str(tmp_path / "one"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["files"]) == 1 and "errors" not in doc  # no reference, no error curves
    one = Image.open(doc["files"][0]).size
    assert one[0] == two[0] and two[1] > 1.8 * one[1] - 60  # a second panel below the first


def test_plot_unknown_camera_and_pose_set_fail_in_one_line(tiny_scene_master, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    assert main(["plot", str(tiny_scene_master), "--poses", "original", "--sensor", "nope", "--out",
                 str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no camera 'nope'" in err and "fix: use one of" in err
    assert main(["plot", str(tiny_scene_master), "--poses", "origina", "--out", str(tmp_path)]) == 1
    assert "did you mean 'original'" in capsys.readouterr().err


def test_plot_without_matplotlib_names_the_extra(tmp_path, capsys, monkeypatch):
    path, _ = posed_scene(tmp_path / "scene")
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now fails as if not installed
    assert main(["plot", str(path), "--poses", "original"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs matplotlib" in err and "pip install 'drivepose[plots]'" in err
    assert main(["plot", str(path), "--poses", "original", "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["error"]["type"] == "MissingDependencyError" and "drivepose[plots]" in doc["error"]["fix"]


def test_plot_default_folder_and_panel_width(tmp_path, capsys, monkeypatch):
    pytest.importorskip("matplotlib")
    path, _ = posed_scene(tmp_path / "scene")
    monkeypatch.chdir(tmp_path)
    assert main(["plot", str(path), "--poses", "original", "--frames", "1", "--panel-width", "300", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["files"] == ["scene-plots/cam_0-000001.png"]
    narrow = Image.open(tmp_path / doc["files"][0]).size
    assert main(["plot", str(path), "--poses", "original", "--frames", "1", "--panel-width", "600", "--json"]) == 0
    capsys.readouterr()
    wide = Image.open(tmp_path / doc["files"][0]).size
    assert wide[0] - narrow[0] == pytest.approx(300, abs=8)
    assert main(["plot", str(path), "--poses", "original", "--panel-width", "4", "--out", "other"]) == 1
    assert "--panel-width" in capsys.readouterr().err and not (tmp_path / "other").exists()
