"""`drivepose optimize SCENE --method NAME [--init original] [--subsequences all|ID,...] [--config FILE]
[--set k=v ...] [--out-poses NAME] [--overwrite] [--device auto|cpu|cuda] [--stage STAGE] [--json]`.

Runs an optimizer plugin and writes its poses as a new pose set (default name: the method name). The run folder
`SCENE/runs/<out-poses>/` holds the optimizer's checkpoints (a rerun with the same settings resumes), the config
(`config.yaml`, reusable with `--config`) and `record.json` (the optimizer's record, wall time, versions).
`--overwrite` replaces an existing pose set of that name and starts the run from scratch.
The work is done by `drivepose.optimization.run_optimizer` (also used by `drivepose bench`).
"""
from __future__ import annotations

from pathlib import Path

import click

from .common import emit_json, progress


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(path_type=Path))
@click.option("--method", required=True, help="Optimizer plugin (see `drivepose plugins list --kind optimizer`).")
@click.option("--init", "init", default="original", show_default=True, help="Pose set to start from.")
@click.option("--subsequences", default="all", show_default=True, help="'all' or comma-separated subsequence ids.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML file with optimizer options.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override one optimizer option.")
@click.option("--out-poses", default=None, help="Name of the pose set to write [default: the method name].")
@click.option("--overwrite", is_flag=True, help="Replace an existing pose set of that name (restarts the run).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help="Device for optimizers with a `device` option [default: the optimizer's].")
@click.option("--stage", default=None, help="Stage for optimizers with a `stage` option (same as --set stage=...).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def optimize(scene_path: Path, method: str, init: str, subsequences: str, config_file: Path | None,
             overrides: tuple[str, ...], out_poses: str | None, overwrite: bool, device: str | None,
             stage: str | None, as_json: bool) -> None:
    """Refine the poses of SCENE with optimizer --method and write them as a new pose set."""
    from drivepose.optimization import InvalidArgumentError, run_optimizer

    from .info import require_scene_directory

    scene_path = require_scene_directory(scene_path, "optimize")
    try:
        summary = run_optimizer(scene_path, method, init, subsequences, config_file, list(overrides), out_poses,
                                overwrite, device, stage, progress(), warn=lambda m: click.echo(m, err=True))
    except InvalidArgumentError as e:
        raise click.BadParameter(e.what, param_hint=e.param) from None
    summary.pop("config_hash", None)
    if as_json:
        emit_json(summary)
        return
    out_name, seconds, changes = summary["pose_set"], summary["wall_time_s"], summary["changes"]
    click.echo(f"wrote pose set {out_name!r} ({summary['path']}) with {method} from {init!r} in {seconds:.1f} s")
    for sensor, c in changes["extrinsics"].items():
        click.echo(f"  extrinsic {sensor}: moved {c['rotation_deg']:.3f} deg, {100 * c['translation_m']:.2f} cm")
    tr = changes["trajectory"]
    click.echo(f"  trajectory: moved {100 * tr['mean_translation_m']:.2f} cm on average "
               f"(max {100 * tr['max_translation_m']:.2f} cm), {tr['mean_rotation_deg']:.3f} deg")
    click.echo(f"  config and record: {Path(summary['config']).parent}")
