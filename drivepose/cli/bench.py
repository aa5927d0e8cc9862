"""`drivepose bench SCENE... [--poses original,kiss-icp,...] [--metrics all|a,b] [--subsequences all|ID,...]
[--config FILE] [--set metric.key=v] [--optimizer-set NAME.key=v] [--reference ground_truth] [--include-reference]
[--true-error absolute|aligned] [--out DIR] [--cache-dir DIR] [--no-plots] [--no-select]
[--select-rule spread|majority|borda|family] [--close-tolerance R] [--force]
[--executor process|sequential|ray] [--workers N] [--address RAY_ADDRESS] [--json]`
or `drivepose bench BENCH.yaml [same options, which override the file]`.

Runs the optimizers named in `--poses` whose pose set the scene lacks (`NAME=METHOD` writes pose set NAME with
optimizer METHOD), scores every pose set on every subsequence with the metrics (cached: a rerun computes only what
changed), prints the leaderboard, selects the best pose set per subsequence (`--select-rule`, default `spread`; flagged
"too close to call" where a metric change within `--close-tolerance` would change the choice) and writes pose set
`selected`, the tables (Markdown, CSV, JSON) and plots into `--out` (default SCENE/bench/). With `--cache-dir DIR`
(or `DRIVEPOSE_CACHE_DIR`) the metric caches and results, and the default `--out`, go to `DIR/<scene name>-<id>/`
(`drivepose.evaluation.store`) instead of the scene. Jobs run in a local process pool by default
(`drivepose.parallel.executors`). See docs/bench.md.
"""
from __future__ import annotations

from pathlib import Path

import click

from .common import emit_json, progress
from .evaluate import cache_dir_option


def _optimizer_entries(poses: str | None, optimizer_sets: tuple[str, ...]):
    """`--poses` items `NAME=METHOD` and `--optimizer-set NAME.KEY=VALUE` -> (pose names, optimizer entries)."""
    from drivepose.bench.spec import OptimizerEntry, split_names

    names, methods = [], {}
    for item in split_names(poses) if poses else []:
        name, sep, method = item.partition("=")
        names.append(name.strip())
        if sep:
            if not method.strip():
                raise click.BadParameter(f"{item!r}: write NAME=METHOD", param_hint="--poses")
            methods[name.strip()] = method.strip()
    overrides: dict[str, list[str]] = {}
    for text in optimizer_sets:
        key, sep, value = text.partition("=")
        name, dot, rest = key.partition(".")
        if not sep or not dot or not rest:
            raise click.BadParameter(f"{text!r} is not NAME.KEY=VALUE", param_hint="--optimizer-set")
        if name not in names:
            raise click.BadParameter(f"{text!r} names {name!r}, which is not in --poses", param_hint="--optimizer-set")
        overrides.setdefault(name, []).append(f"{rest}={value}")
    entries = [OptimizerEntry(n, methods.get(n, n), overrides=overrides.get(n, [])) for n in names
               if n in methods or n in overrides]
    return names, entries


@click.command()
@click.argument("inputs", metavar="SCENE... | BENCH.yaml", nargs=-1, required=True,
                type=click.Path(path_type=Path))
@click.option("--poses", default=None, help="Pose sets to compare, comma-separated: existing pose sets, optimizer "
                                            "names (run when the pose set is missing), NAME=METHOD, or 'all' "
                                            "[default: all].")
@click.option("--metrics", "metric_spec", default=None, help="'all' or comma-separated metric names [default: all].")
@click.option("--subsequences", default=None, help="'all' or comma-separated subsequence ids [default: all].")
@click.option("--config", "metric_config", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YAML file: metric name -> options.")
@click.option("--set", "metric_overrides", multiple=True, metavar="METRIC.KEY=VALUE", help="Override a metric option.")
@click.option("--optimizer-set", "optimizer_sets", multiple=True, metavar="NAME.KEY=VALUE",
              help="Option of the optimizer that writes pose set NAME (from --poses).")
@click.option("--reference", default=None, help="Pose set of true poses, used where present [default: ground_truth].")
@click.option("--include-reference", is_flag=True, default=None,
              help="Show the reference as a column (never ranked or voted for).")
@click.option("--true-error", type=click.Choice(["absolute", "aligned"]), default=None,
              help="True error on the poses as stored or after rigid alignment per subsequence [default: absolute].")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder [default: SCENE/bench/ (with --cache-dir: the scene's folder there), or the "
                   "benchmark file's `out`].")
@cache_dir_option
@click.option("--plots/--no-plots", default=None, help="Write PNG plots [default: on].")
@click.option("--select/--no-select", default=None, help="Write pose set `selected` from the vote [default: on].")
@click.option("--select-rule", type=click.Choice(["spread", "majority", "borda", "family"]), default=None,
              help="How the metrics choose the best pose set per subsequence; majority is the paper's vote "
                   "(docs/bench.md) [default: spread].")
@click.option("--close-tolerance", type=click.FloatRange(0, 1, max_open=True), default=None,
              help="Relative metric change within which candidates are too close to call [default: 0.01].")
@click.option("--force", is_flag=True, help="Recompute stored metric results.")
@click.option("--executor", type=click.Choice(["process", "sequential", "ray"]), default="process",
              show_default=True, help="Where jobs run: a local process pool, this process, or a Ray cluster.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Parallel jobs [default: one per core, at most one per job; Ray: the cluster's CPUs].")
@click.option("--address", default=None, help="Ray cluster address (with --executor ray) [default: a local instance].")
@click.option("--json", "as_json", is_flag=True, help="Print the leaderboard document as JSON on stdout.")
def bench(inputs, poses, metric_spec, subsequences, metric_config, metric_overrides, optimizer_sets, reference,
          include_reference, true_error, out, cache_dir, plots, select, select_rule, close_tolerance, force, executor,
          workers, address, as_json):
    """Optimize, score and rank pose sets of SCENE(s) or of a benchmark file; select the best per subsequence."""
    from drivepose.bench.runner import run_bench
    from drivepose.bench.spec import from_cli, load_bench_file, split_names

    files = [p for p in inputs if p.is_file()]
    if files:
        if len(inputs) > 1:
            raise click.BadParameter("give one benchmark file, or scene folders, not both",
                                     param_hint="SCENE... | BENCH.yaml")
        spec = load_bench_file(files[0], out)
        if poses is not None:
            names, entries = _optimizer_entries(poses, optimizer_sets)
            spec.poses = names
            known = {e.name for e in spec.optimizers}
            spec.optimizers += [e for e in entries if e.name not in known]
        elif optimizer_sets:
            raise click.BadParameter("needs --poses", param_hint="--optimizer-set")
        if metric_spec is not None:
            spec.metrics = "all" if metric_spec.strip() == "all" else split_names(metric_spec)
        if subsequences is not None:
            spec.subsequences = "all" if subsequences.strip() == "all" else split_names(subsequences)
        if metric_config is not None:
            spec.metric_config = metric_config.resolve()
        spec.metric_overrides += list(metric_overrides)
    else:
        names, entries = _optimizer_entries(poses or "all", optimizer_sets)
        if out is None and len(inputs) == 1 and cache_dir is not None:
            from drivepose.evaluation.store import scene_store

            out = scene_store(inputs[0], cache_dir) / "bench"
        spec = from_cli(list(inputs), ",".join(names), metric_spec or "all", subsequences or "all", out,
                        optimizers=entries, metric_config=metric_config.resolve() if metric_config else None,
                        metric_overrides=list(metric_overrides))
    for attr, value in (("reference", reference), ("include_reference", include_reference),
                        ("true_error", true_error), ("plots", plots), ("select", select),
                        ("select_rule", select_rule), ("close_tolerance", close_tolerance)):
        if value is not None:
            setattr(spec, attr, value)
    spec.force = force
    from drivepose.parallel.executors import make_executor

    reporter = progress()
    with make_executor(executor, workers, address, progress=reporter) as jobs_executor:
        doc = run_bench(spec, reporter, executor=jobs_executor, cache_dir=cache_dir)
    if as_json:
        emit_json(doc)
        return
    from rich.console import Console

    from drivepose.bench.leaderboard import print_rich

    console = Console()
    print_rich(doc, console)
    for message in doc["warnings"]:
        click.echo(message, err=True)
    s = doc["stats"]
    click.echo(f"{s['metric_jobs']} metric results ({s['computed']} computed, {s['cached']} reused), "
               f"{s['optimizers_run']} optimizer runs, {s['wall_time_s']:.1f} s")
    for d in doc["datasets"]:
        for label, sel in d["selection"].items():
            if sel["path"]:
                click.echo(f"pose set 'selected' of {label}: {sel['path']}"
                           f"{' (updated)' if sel['written'] else ' (unchanged)'}")
            elif sel.get("not_written"):
                click.echo(f"pose set 'selected' of {label} not written: {sel['not_written']}")
    click.echo(f"leaderboard: {doc['files']['leaderboard_md']} (also .csv, .json); vote: {doc['files']['vote_md']}")
    if doc["plots"]["written"]:
        click.echo(f"plots: {Path(doc['plots']['written'][0]).parent.parent}")
    elif doc["plots"].get("skipped"):
        click.echo(f"plots skipped: {doc['plots']['skipped']}")
