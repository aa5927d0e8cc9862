"""`drivepose view SCENE --poses A,B [--out FILE.rrd] [--every N] [--max-frames N] [--spawn] [--json]`."""
from __future__ import annotations

from pathlib import Path

import click

from .common import emit_json, progress


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(path_type=Path))
@click.option("--poses", required=True, help="Comma-separated pose sets, one subtree each (e.g. original,moisst).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="The .rrd file to write (default: ./<scene folder name>.rrd).")
@click.option("--every", type=int, default=1, show_default=True, help="Keep every N-th frame of each sensor.")
@click.option("--max-frames", type=int, default=None, help="At most this many frames per sensor (after --every).")
@click.option("--subsequence", default=None, help="Only the frames inside this subsequence id.")
@click.option("--image-downscale", type=int, default=2, show_default=True,
              help="Average images over N x N pixel blocks (1: full size).")
@click.option("--max-points", type=int, default=50_000, show_default=True,
              help="At most this many points per LiDAR scan (a fixed random subset; 0: every point).")
@click.option("--no-images", is_flag=True, help="Leave the camera images out (frusta and poses stay).")
@click.option("--spawn", is_flag=True, help="Open the Rerun viewer on the file once it is written.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout (the written file).")
def view(scene_path: Path, poses: str, out: Path | None, every: int, max_frames: int | None, subsequence: str | None,
         image_downscale: int, max_points: int, no_images: bool, spawn: bool, as_json: bool) -> None:
    """Write a Rerun recording of SCENE under each pose set of --poses: LiDAR clouds in the world, camera frusta
    with their images and masks, rig trajectories and boxes on one timeline (sensor time). Open it with
    `rerun FILE.rrd`. Needs rerun-sdk (drivepose[view])."""
    from drivepose import open_scene
    from drivepose.evaluation.runner import select_pose_sets
    from drivepose.viz.rerun_view import ViewOptions, require_rerun, spawn_viewer, write_recording

    from .info import require_scene_directory

    require_rerun()
    scene = open_scene(require_scene_directory(scene_path, "view"))
    names = select_pose_sets(scene, poses)
    options = ViewOptions(every=every, max_frames=max_frames, image_downscale=image_downscale,
                          max_points=max_points or None, images=not no_images, subsequence=subsequence)
    out = out if out is not None else Path(f"{scene.path.resolve().name}.rrd")
    summary = write_recording(scene, names, out, progress(), options)
    if spawn:
        spawn_viewer(out)
    if as_json:
        emit_json(summary)
        return
    click.echo(f"wrote {summary['file']} ({summary['bytes'] / 1e6:.1f} MB, pose sets {', '.join(names)}); "
               f"open it with: rerun {summary['file']}")
