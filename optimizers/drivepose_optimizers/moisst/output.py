"""MOISST's output assembly lives in core (`drivepose.nerf.output`, shared with `soac`); re-exported here so the
plugin's public names stay where they were."""
from drivepose.nerf.output import SubsequenceCorrection, build_pose_set, trajectory_twists

__all__ = ["SubsequenceCorrection", "build_pose_set", "trajectory_twists"]
