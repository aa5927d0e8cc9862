"""`drivepose compare --align` against evo itself (the `test` extra installs it), on TUM and KITTI exports of the
tiny scene: unaligned, `positions` (= `evo_ape --align`) and `positions-scale` (= `--align --correct_scale`) APE
and RPE agree to 1e-6 relative; the default `poses` alignment is a different, pose-based fit."""
from __future__ import annotations

import copy
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from drivepose import open_scene
from drivepose.cli.main import cli
from drivepose.compare import ALIGNMENTS, trajectory_errors
from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory

evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo comes with the test extra: pip install -e '.[test]'")
from evo.core import sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402

REL = 1e-6
ESTIMATES = ["original", "drifted"]  # original: position noise only; drifted: rotation noise and a 2 % scale error


def drifted(truth: PoseSet) -> PoseSet:
    """Ground truth with 0.3 deg / 3 cm noise per pose and positions scaled by 1.02 about the first one."""
    rng = np.random.default_rng(7)
    T = truth.trajectory.T_world_from_x.copy()
    T[:, :3, 3] = T[0, :3, 3] + 1.02 * (T[:, :3, 3] - T[0, :3, 3])
    T = T @ np.stack([se3.random_perturbation(rng, 0.3, 0.03) for _ in range(len(T))])
    return PoseSet("drifted", truth.reference_sensor, {k: v.copy() for k, v in truth.extrinsics.items()},
                   Trajectory(truth.trajectory.timestamps_ns.copy(), T), metadata={"method": "test drift"})


def run_cli(*args: str) -> str:
    result = CliRunner().invoke(cli, list(args))
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def exported(tiny_scene_master, tmp_path_factory):
    """Scene copy with a `drifted` pose set; its rig trajectories as TUM and KITTI files; drivepose's numbers."""
    root = tmp_path_factory.mktemp("evo")
    scene_path = root / "tiny"
    shutil.copytree(tiny_scene_master, scene_path, symlinks=True)
    scene = open_scene(scene_path)
    scene.write_pose_set(drifted(scene.pose_set("ground_truth")))
    files = {}
    for poses in ["ground_truth", *ESTIMATES]:
        for fmt in ("tum", "kitti"):
            out = root / f"{poses}_{fmt}"
            run_cli("export", str(scene_path), "--poses", poses, "--format", fmt, "--sensor", "rig", "--out", str(out))
            files[poses, fmt] = out / f"rig_{fmt}.txt"
    numbers = {(poses, align): json.loads(run_cli("compare", str(scene_path), "--poses", poses, "--align", align,
                                                  "--json"))["trajectory"]
               for poses in ESTIMATES for align in ALIGNMENTS}
    return files, numbers


def read_pair(files, poses: str, fmt: str):
    if fmt == "tum":
        ref = file_interface.read_tum_trajectory_file(files["ground_truth", "tum"])
        est = file_interface.read_tum_trajectory_file(files[poses, "tum"])
        return sync.associate_trajectories(ref, est)
    return (file_interface.read_kitti_poses_file(files["ground_truth", "kitti"]),
            file_interface.read_kitti_poses_file(files[poses, "kitti"]))


def ape(ref, est, relation, statistic="rmse") -> float:
    metric = evo_metrics.APE(relation)
    metric.process_data((ref, est))
    return float(metric.get_statistic(evo_metrics.StatisticsType(statistic)))


def rpe(ref, est, relation) -> float:
    metric = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
    metric.process_data((ref, est))
    return float(metric.get_statistic(evo_metrics.StatisticsType.rmse))


TRANSLATION = evo_metrics.PoseRelation.translation_part
ROTATION_DEG = evo_metrics.PoseRelation.rotation_angle_deg


def close(drivepose_value: float, evo_value: float, abs_tol: float = 1e-12) -> bool:
    return drivepose_value == pytest.approx(evo_value, rel=REL, abs=abs_tol)


@pytest.mark.parametrize("fmt", ["tum", "kitti"])
@pytest.mark.parametrize("poses", ESTIMATES)
def test_unaligned_ape_and_rpe_match_evo(exported, poses, fmt):
    files, numbers = exported
    ref, est = read_pair(files, poses, fmt)
    ours = numbers[poses, "none"]
    assert ours["frames"] == est.num_poses == ref.num_poses
    assert close(ours["ate_rmse_m"], ape(ref, est, TRANSLATION))
    assert close(ours["ate_mean_m"], ape(ref, est, TRANSLATION, "mean"))
    assert close(ours["ate_max_m"], ape(ref, est, TRANSLATION, "max"))
    # evo's angle is an arccos, whose precision near 0 deg is ~1e-6 deg
    assert close(ours["rotation_rmse_deg"], ape(ref, est, ROTATION_DEG), abs_tol=1e-5)
    assert close(ours["rpe_translation_rmse_m"], rpe(ref, est, TRANSLATION))
    assert close(ours["rpe_rotation_rmse_deg"], rpe(ref, est, ROTATION_DEG), abs_tol=1e-5)
    assert ours["ate_aligned_rmse_m"] == ours["ate_rmse_m"] and ours["alignment"]["scale"] == 1.0


@pytest.mark.parametrize("fmt", ["tum", "kitti"])
@pytest.mark.parametrize("poses", ESTIMATES)
@pytest.mark.parametrize("align", ["positions", "positions-scale"])
def test_aligned_ape_and_rpe_match_evo(exported, poses, fmt, align):
    files, numbers = exported
    ref, est = read_pair(files, poses, fmt)
    aligned = copy.deepcopy(est)
    _, _, scale = aligned.align(ref, correct_scale=align == "positions-scale")
    ours = numbers[poses, align]
    assert ours["alignment"]["method"] == align
    assert close(ours["alignment"]["scale"], float(scale))
    assert close(ours["ate_aligned_rmse_m"], ape(ref, aligned, TRANSLATION))
    assert close(ours["ate_aligned_max_m"], ape(ref, aligned, TRANSLATION, "max"))
    assert close(ours["rotation_aligned_rmse_deg"], ape(ref, aligned, ROTATION_DEG), abs_tol=1e-5)
    assert close(ours["rpe_aligned_translation_rmse_m"], rpe(ref, aligned, TRANSLATION))
    assert close(ours["ate_rmse_m"], ape(ref, est, TRANSLATION))  # the raw numbers do not depend on --align


def test_scale_alignment_recovers_the_injected_scale(exported):
    _, numbers = exported
    assert numbers["drifted", "positions-scale"]["alignment"]["scale"] == pytest.approx(1 / 1.02, rel=5e-3)
    assert numbers["original", "positions"]["alignment"]["scale"] == 1.0


def test_default_pose_alignment_is_not_evos(exported):
    """The default fits the axis tips too: on this nearly straight drive evo's position-only fit spends a rotation
    about the path on the position noise, which the pose-based fit does not."""
    _, numbers = exported
    poses, positions = numbers["original", "poses"], numbers["original", "positions"]
    assert poses["alignment"]["method"] == "poses"
    assert positions["ate_aligned_rmse_m"] < poses["ate_aligned_rmse_m"]  # Umeyama minimises exactly this
    assert poses["rotation_aligned_rmse_deg"] < positions["rotation_aligned_rmse_deg"]


def test_trajectory_errors_default_and_unknown_alignment(exported):
    import drivepose.compare as compare

    t = np.arange(5, dtype=np.int64) * 100_000_000
    T = se3.make(np.eye(3), np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)])
    trajectory = Trajectory(t, T)
    assert trajectory_errors(trajectory, trajectory)["alignment"]["method"] == compare.DEFAULT_ALIGNMENT == "poses"
    with pytest.raises(compare.DriveposeError, match="unknown alignment"):
        trajectory_errors(trajectory, trajectory, alignment="se3")


def test_cli_choices_are_the_alignments():
    from drivepose.cli.compare import compare

    option = next(p for p in compare.params if p.name == "alignment")
    assert list(option.type.choices) == list(ALIGNMENTS) and option.default == "poses"
    assert "evo_ape --align" in option.help
