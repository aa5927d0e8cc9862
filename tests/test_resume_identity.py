"""A checkpointed run resumes only under its own identity; an option added after the checkpoint counts as its
default."""
import pytest
import yaml

from drivepose.errors import DriveposeError
from drivepose.optimization import check_run_dir


def _saved(run_dir, config):
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"run": {"method": "m"}, "config": config}))


def _identity(config):
    return {"method": "m", "config": config}


def test_an_option_the_checkpoint_lacks_counts_as_its_default(tmp_path):
    run = tmp_path / "run"
    _saved(run, {"seed": 0, "photometric": {"enabled": True}})
    defaults = {"seed": 0, "photometric": {"enabled": True, "view_margin_px": 0}}
    check_run_dir(run, _identity({"seed": 0, "photometric": {"enabled": True, "view_margin_px": 0}}), False,
                  defaults=defaults)
    with pytest.raises(DriveposeError, match="different config"):  # set to something else: another run
        check_run_dir(run, _identity({"seed": 0, "photometric": {"enabled": True, "view_margin_px": 10}}), False,
                      defaults=defaults)


def test_a_changed_value_is_refused_and_overwrite_starts_afresh(tmp_path):
    run = tmp_path / "run"
    _saved(run, {"seed": 0})
    with pytest.raises(DriveposeError, match="different config"):
        check_run_dir(run, _identity({"seed": 1}), False, defaults={"seed": 0})
    check_run_dir(run, _identity({"seed": 1}), True)
    assert not run.exists()


def test_a_run_killed_while_its_pose_set_is_written_reruns_plainly(tiny_scene, monkeypatch):
    """The record is written before the pose set: a run stopped in between leaves no pose set, so the same command
    reruns (before, the pose set came first and a kill before record.json left a result whose record was lost)."""
    from drivepose import open_scene
    from drivepose.format.v1 import Scene
    from drivepose.optimization import run_optimizer

    def killed(self, pose_set, overwrite=False):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(Scene, "write_pose_set", killed)
        with pytest.raises(KeyboardInterrupt):
            run_optimizer(tiny_scene, "kiss-icp")
    assert "kiss-icp" not in open_scene(tiny_scene).pose_sets()
    assert (tiny_scene / "runs" / "kiss-icp" / "record.json").is_file()
    summary = run_optimizer(tiny_scene, "kiss-icp")
    assert summary["pose_set"] == "kiss-icp" and "kiss-icp" in open_scene(tiny_scene).pose_sets()


def test_overwrite_keeps_the_record_of_the_pose_set_still_in_place(tmp_path):
    """`--overwrite` discards checkpoints and config but not record.json: until the new run writes its pose set and
    record, the old pose set stays and so does its record (a run killed meanwhile used to leave it without one)."""
    run = tmp_path / "run"
    _saved(run, {"seed": 0})
    (run / "record.json").write_text("{}")
    (run / "moisst_checkpoint.pt").write_text("x")
    (run / "sub").mkdir()
    check_run_dir(run, _identity({"seed": 1}), True)
    assert sorted(p.name for p in run.iterdir()) == ["record.json"]
