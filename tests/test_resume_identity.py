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
