"""`drivepose plot SCENE --poses A,B [--sensor CAM] [--frames ...] [--reference NAME] [--out DIR] [--json]`."""
from __future__ import annotations

from pathlib import Path

import click

from .common import emit_json, progress


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(path_type=Path))
@click.option("--poses", required=True, help="Comma-separated pose sets, one panel each (e.g. original,moisst).")
@click.option("--sensor", "camera", default=None, help="Camera whose images to draw (default: the first camera).")
@click.option("--lidar", default=None, help="LiDAR whose scans to project (default: the first LiDAR).")
@click.option("--frames", default=None,
              help="Camera frame indices (0,7,14) or a range start:stop[:step] (default: 3 evenly spaced frames).")
@click.option("--reference", default=None,
              help="Pose set taken as the truth (e.g. ground_truth): adds the camera pose error to each panel and "
                   "a figure of the error over every frame.")
@click.option("--max-depth", "max_depth_m", type=float, default=None,
              help="Depth (m) at the end of the colour scale; farther points are left out (default: the 95th "
                   "percentile of the drawn depths, every point drawn).")
@click.option("--panel-width", "panel_width_px", type=int, default=None,
              help="Width of each image panel in pixels (default: the image's, between 480 and 1400).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Folder for the PNGs (default: ./<scene folder name>-plots).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout (the written files).")
def plot(scene_path: Path, poses: str, camera: str | None, lidar: str | None, frames: str | None,
         reference: str | None, max_depth_m: float | None, panel_width_px: int | None, out: Path | None,
         as_json: bool) -> None:
    """PNGs of SCENE's LiDAR points projected into camera images under each pose set of --poses, coloured by
    depth: misaligned calibration shows as points off their edges. Needs matplotlib (drivepose[plots])."""
    from drivepose import open_scene
    from drivepose.evaluation.runner import select_pose_sets
    from drivepose.viz.plot import require_matplotlib, write_plots

    from .info import require_scene_directory

    require_matplotlib()
    scene = open_scene(require_scene_directory(scene_path, "plot"))
    names = select_pose_sets(scene, poses)
    if reference is not None:
        select_pose_sets(scene, [reference])
    out = out if out is not None else Path(f"{scene.path.resolve().name}-plots")
    summary = write_plots(scene, names, camera, frames, out, progress(), lidar=lidar, reference=reference,
                          max_depth_m=max_depth_m, panel_width_px=panel_width_px)
    if as_json:
        emit_json(summary)
        return
    for f in summary["files"]:
        click.echo(f"wrote {f}")
