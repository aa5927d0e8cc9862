"""`drivepose evaluate SCENE --poses NAME[,NAME...] [--metrics all|a,b] [--subsequences all|ID,...]
[--config FILE] [--set metric.key=v] [--cache-dir DIR] [--force] [--json]`.

A thin layer over `drivepose.evaluation.runner`: results are stored under `SCENE/results/` (with `--cache-dir DIR`
or `DRIVEPOSE_CACHE_DIR`: under `DIR/<scene name>-<id>/`, `drivepose.evaluation.store`) and reused on rerun
(`--force` recomputes). `--config` is YAML mapping metric names to their options; `--set` takes `metric.key=value`.
"""
from __future__ import annotations

from pathlib import Path

import click

from drivepose.bench.leaderboard import format_value

from .common import emit_json, progress


def cache_dir_option(command):
    """`--cache-dir DIR` (also `DRIVEPOSE_CACHE_DIR`) of the commands that score scenes: evaluate, bench, demo."""
    return click.option(
        "--cache-dir", "cache_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
        envvar="DRIVEPOSE_CACHE_DIR", show_envvar=True,
        help="Keep metric caches and results in DIR/<scene name>-<id>/ instead of inside the scene, which is then "
             "only read (read-only datasets); moving DIR keeps every result.")(command)


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(path_type=Path))
@click.option("--poses", required=True, help="Comma-separated pose set names, or 'all'.")
@click.option("--metrics", "metric_spec", default="all", show_default=True,
              help="'all' or comma-separated metric names (see `drivepose plugins list --kind metric`).")
@click.option("--subsequences", default="all", show_default=True, help="'all' or comma-separated subsequence ids.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML file: metric name -> options.")
@click.option("--set", "overrides", multiple=True, metavar="METRIC.KEY=VALUE", help="Override one metric option.")
@cache_dir_option
@click.option("--force", is_flag=True, help="Recompute results that are already stored.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def evaluate(scene_path: Path, poses: str, metric_spec: str, subsequences: str, config_file: Path | None,
             overrides: tuple[str, ...], cache_dir: Path | None, force: bool, as_json: bool) -> None:
    """Score pose sets of SCENE with metric plugins (no ground truth needed)."""
    from drivepose import open_scene
    from drivepose.evaluation.runner import prepare_metrics, run_evaluation

    metrics = prepare_metrics(metric_spec, config_file, list(overrides))
    scene = open_scene(scene_path)
    evaluation = run_evaluation(scene, poses, metrics, subsequences, progress(), force=force,
                                cache_dir=cache_dir)
    if as_json:
        emit_json(evaluation.to_dict())
        return
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console()
    table = Table(title=f"{evaluation.scene}: {len(evaluation.results)} results "
                        f"({evaluation.computed} computed, {len(evaluation.results) - evaluation.computed} reused)")
    table.add_column("subsequence")
    table.add_column("pose set")
    names = list(evaluation.metrics)
    for name in names:
        m = evaluation.metrics[name]
        arrow = "↑" if m["higher_is_better"] else "↓"
        unit = f" [{m['unit']}]" if m["unit"] else ""
        table.add_column(escape(f"{name} {arrow}{unit}"), justify="right")
    notes: dict[str, int] = {}
    for sub in evaluation.subsequences:
        for pose_set in evaluation.pose_sets:
            cells = []
            for name in names:
                r = evaluation.result(sub, pose_set, name)
                text = format_value(r.value)
                if r.value is None and r.reason:
                    mark = notes.setdefault(f"{name}: {r.reason}", len(notes) + 1)
                    text += f" ({mark})"
                cells.append(text)
            table.add_row(sub, pose_set, *cells)
    console.print(table)
    for note, mark in notes.items():
        console.print(escape(f"({mark}) {note}"))
    if evaluation.store != evaluation.scene_path:
        click.echo(f"results: {evaluation.store / 'results'}")
