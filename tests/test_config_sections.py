"""The sectioned configurations: dotted `--set` keys and YAML sections, errors that name the new key of an old
flat one, and help texts of inherited and nested fields."""
import pytest

from drivepose.config import build_config, describe_config, load_config, unflatten
from drivepose.errors import ConfigError
from drivepose.nerf.config import NerfConfig
from drivepose_metrics.nvs.config import LpipsConfig
from drivepose_optimizers.moisst.config import Config as MoisstConfig
from drivepose_optimizers.nerfacto.config import Config as NerfactoConfig
from drivepose_optimizers.soac.config import Config as SoacConfig


def test_dotted_overrides_and_yaml_sections_set_the_same_fields(tmp_path):
    by_set = load_config(MoisstConfig, None, ["photometric.blur_px=[2,1]", "schedule.image_blur_px=1.5"])
    path = tmp_path / "moisst.yaml"
    path.write_text("photometric:\n  blur_px: [2, 1]\nschedule:\n  image_blur_px: 1.5\n")
    by_file = load_config(MoisstConfig, path)
    assert by_set == by_file
    assert by_set.photometric.blur_px == [2.0, 1.0] and by_set.photometric.iterations == 400
    # a partial section keeps the rest of the section's own defaults (MOISST's frozen extrinsics in stage 1)
    assert by_set.schedule.pose_warmup == 1.0


@pytest.mark.parametrize("cls,old,new", [(MoisstConfig, "photometric_blur_px", "photometric.blur_px"),
                                         (MoisstConfig, "calibration_iterations", "calibration.iterations"),
                                         (MoisstConfig, "subsequence_workers", "execution.subsequence_workers"),
                                         (SoacConfig, "overlap_weight", "overlap.weight"),
                                         (NerfactoConfig, "box_along_m", "box.along_m"),
                                         (LpipsConfig, "lpips_net", "backbone.net")])
def test_an_old_flat_key_names_its_new_key(cls, old, new, tmp_path):
    with pytest.raises(ConfigError, match=f"is now '{new}'") as e:
        load_config(cls, None, [f"{old}=1"])
    assert f"--set {old}" in str(e.value)
    path = tmp_path / "old.yaml"
    path.write_text(f"{old}: 1\n")
    with pytest.raises(ConfigError, match=f"is now '{new}'"):
        load_config(cls, path)


def test_an_unknown_key_still_suggests_close_keys():
    with pytest.raises(ConfigError, match="did you mean 'blur_px'"):
        load_config(MoisstConfig, None, ["photometric.blur=[2]"])


def test_help_of_inherited_and_nested_fields():
    fields = {f.name: f for f in describe_config(SoacConfig)}
    assert fields["device"].help.startswith("auto | cpu")  # inherited from FieldFitConfig
    assert "spawned processes" in fields["execution.subsequence_workers"].help  # the comment lines above it
    assert fields["overlap.stride_px"].default == 4
    assert all(f.help for f in fields.values())


def test_unflatten_nests_dotted_keys():
    assert unflatten({"a.b": 1, "a.c": 2, "d": 3}) == {"a": {"b": 1, "c": 2}, "d": 3}
    config = build_config(NerfConfig, unflatten({"refine.enabled": False, "seed": 4}))
    assert config.refine.enabled is False and config.seed == 4 and config.refine.blur_px == [1.0, 0.5]
    with pytest.raises(ConfigError):
        unflatten({"a": 1, "a.b": 2})
