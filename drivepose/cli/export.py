"""`drivepose export SCENE --poses NAME --format FORMAT --out DIR [options]`."""
from __future__ import annotations

from pathlib import Path

import click

from drivepose.export import FORMATS  # light: the exporters themselves load when used

from .common import emit_json, progress


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(path_type=Path))
@click.option("--poses", "poses", default="original", show_default=True, help="Pose set to export.")
@click.option("--format", "fmt", required=True, type=click.Choice(FORMATS),
              help="Dataset format (the adapter's own files) or nerfstudio, colmap, tum, kitti.")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Folder to write into (for dataset formats: a folder of its own, not the dataset).")
@click.option("--cameras", default=None, help="nerfstudio/colmap: comma-separated cameras (default: all).")
@click.option("--subsequence", default=None, help="Only frames inside this subsequence id.")
@click.option("--sensor", default=None, help="tum/kitti: sensor whose trajectory to write, or 'rig' "
                                             "(default: the reference sensor).")
@click.option("--copy-images", is_flag=True, help="nerfstudio/colmap: copy images instead of symlinking them.")
@click.option("--recenter/--no-recenter", default=None,
              help="Subtract a rounded scene origin (default: on for nerfstudio/colmap, off for tum/kitti).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Dataset formats: set an option of the adapter (e.g. export_source=/data/nuscenes).")
@click.option("--overwrite", is_flag=True, help="Replace files that already exist in --out.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def export(scene_path, poses, fmt, out, cameras, subsequence, sensor, copy_images, recenter, overrides, overwrite,
           as_json):
    """Write pose set --poses of SCENE as --format into --out.

    Dataset formats (kitti360, nuscenes, pandaset, waymo) write only the pose and calibration files the pose set
    changes, at the dataset's relative paths, and never copy the dataset; --out/README.md names the dataset root and
    gives the commands that overlay the files on it (with a backup) or on a merged view of symlinks. nerfstudio
    writes transforms.json, colmap a text model with rigs, tum/kitti trajectory files for evo."""
    from drivepose.export import ExportOptions, export_scene, parse_list

    from .info import require_scene_directory

    scene_path = require_scene_directory(scene_path, "export")
    options = ExportOptions(cameras=parse_list(cameras), subsequence=subsequence, sensor=sensor,
                            copy_images=copy_images, recenter=recenter, adapter_overrides=tuple(overrides))
    summary = export_scene(scene_path, poses, fmt, out, progress(), options, overwrite=overwrite)
    if as_json:
        emit_json(summary)
    else:
        click.echo(f"wrote {summary['path']} ({fmt}, pose set {summary['pose_set']}, {summary['files']} files)")
