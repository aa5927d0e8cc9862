"""`drivepose convert DATASET [SOURCE] --out DIR [--scene NAME] [--config FILE] [--set k=v] [--OPTION VALUE ...]`.

Any `--option value` beyond the fixed ones sets the adapter's config field of that name (dashes become
underscores), so `--preset tiny --seed 3` works for `synthetic` and `--version v1.0-mini` for `nuscenes`.
"""
from __future__ import annotations

import time
from pathlib import Path

import click

from .common import emit_json, progress


def _extra_options(args: list[str]) -> list[str]:
    """Turn `--key value` / `--flag` pairs into `key=value` overrides."""
    overrides = []
    i = 0
    while i < len(args):
        arg = args[i]
        if not arg.startswith("--"):
            raise click.UsageError(f"unexpected argument {arg!r}")
        key = arg[2:]
        if "=" in key:
            key, value = key.split("=", 1)
            i += 1
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            value = args[i + 1]
            i += 2
        else:
            value = "true"
            i += 1
        overrides.append(f"{key.replace('-', '_')}={value}")
    return overrides


@click.command(context_settings={"ignore_unknown_options": True})
@click.argument("dataset")
@click.argument("args", nargs=-1, type=click.UNPROCESSED, metavar="[SOURCE] [--OPTION VALUE]...")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), help="Scene directory to write.")
@click.option("--scene", "scene_name", default=None, help="Scene/sequence name inside SOURCE.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML file with adapter options.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override one adapter option.")
@click.option("--overwrite", is_flag=True, help="Replace an existing scene at --out.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def convert(dataset, args, out, scene_name, config_file, overrides, overwrite, as_json):
    """Convert DATASET (an adapter name, e.g. `synthetic`, `kitti360`) at SOURCE into a scene at --out.

    Further `--option value` pairs set the adapter's options, e.g. `--preset tiny --seed 3` for `synthetic`;
    `drivepose plugins show adapter DATASET` lists them."""
    from drivepose.config import load_config
    from drivepose.errors import DriveposeError
    from drivepose.plugins import load_plugin

    args = list(args)
    source = Path(args.pop(0)) if args and not args[0].startswith("--") else None
    adapter_cls = load_plugin("adapter", dataset)
    config = load_config(adapter_cls.Config, config_file, list(overrides) + _extra_options(args))
    if out.exists() and not overwrite:
        raise DriveposeError("output already exists", str(out), "choose another --out or pass --overwrite")
    if out.exists() and overwrite and not (out / "scene.json").exists():
        raise DriveposeError("refusing to overwrite a directory that is not a scene", str(out), "choose another --out")
    adapter = adapter_cls(config)
    started = time.perf_counter()
    if overwrite and out.exists():
        # Build next to it, then swap: the old scene stays intact until the new one is complete.
        tmp_out = out.with_name(f".{out.name}.new")
        import shutil

        shutil.rmtree(tmp_out, ignore_errors=True)
        path = adapter.convert(source, scene_name, tmp_out, progress())
        from drivepose.atomic import replace_directory

        replace_directory(path, out)  # one swap: a kill never leaves --out missing
        path = out
    else:
        path = adapter.convert(source, scene_name, out, progress())
    seconds = time.perf_counter() - started
    from drivepose import open_scene

    scene = open_scene(path)
    summary = {"scene": str(path), "name": scene.name, "adapter": dataset, "seconds": round(seconds, 2),
               "sensors": {n: len(scene.frames(n)) for n in scene.sensors}, "pose_sets": scene.pose_sets(),
               "subsequences": [s.id for s in scene.subsequences()]}
    if as_json:
        emit_json(summary)
    else:
        frames = sum(summary["sensors"].values())
        click.echo(f"wrote {path} ({len(scene.sensors)} sensors, {frames} frames, pose sets "
                   f"{', '.join(summary['pose_sets'])}) in {seconds:.1f} s")
