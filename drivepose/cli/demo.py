"""`drivepose demo [--quick] [--out DIR] [--cache-dir DIR] [--executor process|sequential|ray] [--workers N]
[--address A] [--json]`

The README's quickstart in one command: generate the synthetic scene (`default`, or `tiny` with `--quick`), run
every optimizer plugin that is installed (discovered through `drivepose.plugins`, so optimizers added later join
by themselves; one whose optional dependency is missing, or that fails, is skipped with a note) with a short demo
config, then `drivepose bench` with every available metric: leaderboard, selection, `selected`, plots, and the
true errors against the synthetic ground truth, all under `--out` (default `demo/`, `demo-quick/` with `--quick`).
Rerunning resumes: the scene, finished pose sets (optimizer checkpoints otherwise) and metric results are reused.
`--cache-dir DIR` (or `DRIVEPOSE_CACHE_DIR`) keeps the metric caches and results in `DIR/<scene name>-<id>/` instead
of inside the scene (as `drivepose bench --cache-dir`).

Demo configs: each plugin class says what it runs with in each budget, in a class attribute
`demo_overrides = {"full": ["key=value", ...], "quick": [...], "test": [...]}` (`test` falls back to `quick`); a
plugin without one runs with its defaults. The hidden environment variable `DRIVEPOSE_DEMO_BUDGET=test` makes
`--quick` even smaller (the test suite's end-to-end run).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import click

from .common import emit_json
from .common import progress as make_progress
from .evaluate import cache_dir_option

BUDGETS = ("full", "quick", "test")
SCENE_PRESET = {"full": "default", "quick": "tiny", "test": "tiny"}
SEED = 0


def demo_overrides(cls: type, budget: str) -> list[str]:
    """The `key=value` options of a plugin class for the demo budget: its `demo_overrides[budget]` (`test` falls
    back to `quick`), none if it gives none."""
    own = getattr(cls, "demo_overrides", None) or {}
    key = budget if budget in own else "quick" if budget == "test" and "quick" in own else None
    return [str(o) for o in own[key]] if key is not None else []


def metric_overrides(budget: str) -> list[str]:
    """`metric.key=value` demo options of every metric plugin that loads (the others are `n/a` in the bench)."""
    from drivepose.errors import DriveposeError
    from drivepose.plugins import load_plugin, plugin_names

    out = []
    for name in plugin_names("metric"):
        try:
            cls = load_plugin("metric", name, requirements=False)
        except DriveposeError:
            continue  # the bench records why it cannot run
        out += [f"{name}.{o}" for o in demo_overrides(cls, budget)]
    return out


def discover_optimizers(budget: str) -> tuple[list[Any], list[dict[str, str]]]:
    """Optimizer entries for every installed optimizer plugin that loads here, and notes for the others."""
    from drivepose.bench.spec import OptimizerEntry
    from drivepose.errors import DriveposeError, MissingDependencyError
    from drivepose.plugins import load_plugin, plugin_names

    entries, skipped = [], []
    for name in plugin_names("optimizer"):
        try:
            cls = load_plugin("optimizer", name)
        except MissingDependencyError as e:
            skipped.append({"optimizer": name, "reason": f"missing optional dependency: {e.one_line()}"})
            continue
        except DriveposeError as e:
            skipped.append({"optimizer": name, "reason": f"cannot load it: {e.one_line()}"})
            continue
        entries.append(OptimizerEntry(name, name, overrides=demo_overrides(cls, budget)))
    return entries, skipped


# Optimizers that take longest with the demo configs start first (measured, benchmarks/demo_timing.py), so the
# shorter jobs (the other optimizers, then the metric batches of `original` and the ground truth) fill the other
# workers around them; optimizers not named here follow in discovery order.
RUN_FIRST = ("soac", "moisst", "nerfacto")


def demo_job(job: Any, context: Any) -> Any:
    """A job of the demo's first stage: an optimizer (`try_optimizer_job`) or a metric batch of a pose set that
    exists from the start (`run_metric_batch`)."""
    from drivepose.bench.runner import MetricBatch, run_metric_batch

    if isinstance(job, MetricBatch):
        return run_metric_batch(job, context)
    return try_optimizer_job(job, context)


def try_optimizer_job(job: Any, context: Any) -> dict[str, Any]:
    """`run_optimizer_job`, with an optimizer's own failure returned as a note: one broken optimizer (a plugin
    still being written, a diverged run) must not stop the demo of the others."""
    from drivepose.bench.runner import run_optimizer_job
    from drivepose.errors import DriveposeError

    try:
        return run_optimizer_job(job, context)
    except DriveposeError as e:
        return {"error": e.one_line()}
    except Exception as e:  # noqa: BLE001 - reported in the summary, the demo goes on with the others
        return {"error": f"{type(e).__name__}: {e}"}


def run_demo(out: Path, budget: str, executor: Any, progress: Any, cache_dir: Path | None = None) -> dict[str, Any]:
    """Scene -> optimizers -> bench into `out`; the leaderboard document with a `demo` section. Metric caches and
    results go to `cache_dir` (else `$DRIVEPOSE_CACHE_DIR`, else the scene; `drivepose.evaluation.store`)."""
    from drivepose.atomic import write_json
    from drivepose.evaluation.runner import jsonable

    started = time.perf_counter()
    timings: dict[str, float] = {}
    out = Path(out).resolve()
    scene_path = _demo_scene(out, budget, progress, timings)
    entries, skipped = discover_optimizers(budget)
    metric_options = metric_overrides(budget)
    optimized, subsequences = _optimize(scene_path, entries, budget, metric_options, executor, progress, timings,
                                        cache_dir)
    for name, info in optimized.items():
        if info["status"] == "failed":
            skipped.append({"optimizer": name, "reason": f"failed: {info['reason']}"})
    ran = [e for e in entries if optimized[e.name]["status"] != "failed"]
    doc, spec = _bench(out, scene_path, budget, ran, subsequences, metric_options, executor, progress, timings,
                       cache_dir)
    timings["total_s"] = round(time.perf_counter() - started, 1)
    doc["demo"] = {"budget": budget, "scene": str(scene_path), "preset": SCENE_PRESET[budget], "seed": SEED,
                   "optimizers": optimized, "metric_overrides": spec.metric_overrides, "skipped": skipped,
                   "timings": timings, "executor": executor.describe()}
    write_json(out / "demo.json", jsonable(doc["demo"]))
    return doc


def _demo_scene(out: Path, budget: str, progress: Any, timings: dict[str, float]) -> Path:
    """The synthetic scene of the budget under `out` (kept when it exists)."""
    from drivepose.plugins import create_plugin

    preset = SCENE_PRESET[budget]
    adapter = create_plugin("adapter", "synthetic", overrides=[f"preset={preset}", f"seed={SEED}"])
    scene_path = out / "scenes" / adapter.scenes(None)[0]
    t0 = time.perf_counter()
    if not (scene_path / "scene.json").is_file():
        progress.log(f"generating the synthetic {preset!r} scene (seed {SEED}) into {scene_path}")
        with progress.task("convert", total=1) as task:
            adapter.convert(None, None, scene_path, progress)
            task.advance(1)
    else:
        progress.log(f"reusing the scene {scene_path}")
    timings["convert_s"] = round(time.perf_counter() - t0, 1)
    return scene_path


def _optimize(scene_path: Path, entries: list[Any], budget: str, metric_options: list[str], executor: Any,
              progress: Any, timings: dict[str, float],
              cache_dir: Path | None = None) -> tuple[dict[str, dict[str, Any]], Any]:
    """Every optimizer that has no pose set yet, with its demo config (failures become notes), and beside them the
    metric batches of the pose sets that exist from the start. Returns (what happened per optimizer, the
    subsequences the demo runs on)."""
    import functools

    from drivepose import open_scene
    from drivepose.bench.runner import JobContext, MetricBatch, OptimizerJob

    scene = open_scene(scene_path)
    existing = set(scene.pose_sets())
    # the test budget optimizes and scores the first subsequence only
    subsequences: Any = [scene.subsequences()[0].id] if budget == "test" and scene.subsequences() else "all"
    order = {name: i for i, name in enumerate(RUN_FIRST)}
    todo: list[Any] = sorted((OptimizerJob("synthetic", str(scene_path), e, subsequences) for e in entries
                              if e.name not in existing), key=lambda j: order.get(j.entry.name, len(order)))
    optimized = {e.name: {"method": e.method, "overrides": e.overrides,
                          "status": "reused" if e.name in existing else "run"} for e in entries}
    context = JobContext("all", None, metric_options, False, progress, cache_dir)
    prefetch = _metric_batches_beside(scene, subsequences, existing, context) if todo and not executor.in_process \
        else []
    t0 = time.perf_counter()
    if todo:
        with progress.task("optimize" + (" + metrics of original, ground_truth" if prefetch else ""),
                           total=len(todo) + len(prefetch)) as task:
            progress.log("optimizing: " + ", ".join(f"{j.entry.name} ({' '.join(j.entry.overrides) or 'defaults'})"
                                                    for j in todo))
            for job, summary in executor.map(functools.partial(demo_job, context=context), todo + prefetch):
                if isinstance(job, MetricBatch):
                    progress.log(f"computed {job.label}")
                else:
                    _note_optimizer(optimized[job.entry.name], job.entry.name, summary, progress)
                task.advance(1)
    timings["optimize_s"] = round(time.perf_counter() - t0, 1)
    timings["metric_batches_beside"] = len(prefetch)
    return optimized, subsequences


def _metric_batches_beside(scene: Any, subsequences: Any, existing: set[str], context: Any) -> list[Any]:
    """The metric batches of the pose sets that exist from the start (original, ground truth: the same jobs, with
    the same cache keys, as the bench plans; it then finds them stored), so that no worker idles until the slowest
    optimizer ends. Only worth it with parallel executors."""
    from drivepose.bench.runner import metric_batches, plan_metric_jobs, probe_metric_job
    from drivepose.evaluation.runner import WHOLE_SCENE

    sub_ids = [s.id for s in scene.subsequences()] if subsequences == "all" else list(subsequences)
    jobs = plan_metric_jobs("synthetic", scene, sub_ids or [WHOLE_SCENE],
                            [p for p in ("original", "ground_truth") if p in existing], list(context.metrics.values()))
    return metric_batches([j for j in jobs if probe_metric_job(j, context) is None])


def _note_optimizer(info: dict[str, Any], name: str, summary: dict[str, Any], progress: Any) -> None:
    if "error" in summary:
        info.update(status="failed", reason=summary["error"])
        progress.log(f"{name} failed and is left out: {summary['error']}")
    else:
        info["wall_time_s"] = round(float(summary["wall_time_s"]), 1)
        progress.log(f"optimized {name} in {summary['wall_time_s']:.0f} s")


def _bench(out: Path, scene_path: Path, budget: str, ran: list[Any], subsequences: Any, metric_options: list[str],
           executor: Any, progress: Any, timings: dict[str, float],
           cache_dir: Path | None = None) -> tuple[dict[str, Any], Any]:
    """`drivepose bench` with every available metric on every pose set: vote, selection, plots, ground truth."""
    from drivepose.bench.runner import run_bench
    from drivepose.bench.spec import BenchSpec, DatasetEntry

    spec = BenchSpec(f"demo-{budget}", [DatasetEntry("synthetic", [scene_path])], out,
                     ["original"] + [e.name for e in ran], ran, subsequences, "all", metric_overrides=metric_options)
    t0 = time.perf_counter()
    doc = run_bench(spec, progress, executor=executor, cache_dir=cache_dir)
    timings["bench_s"] = round(time.perf_counter() - t0, 1)
    return doc, spec


TRUE_COLUMNS = (("true_error", "true error m"), ("extrinsic_rotation_deg", "extrinsic rot. deg"),
                ("extrinsic_translation_m", "extrinsic transl. m"), ("ate_rmse_m", "ATE m"))


def print_summary(doc: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    from drivepose.bench.leaderboard import print_rich

    console = Console()
    print_rich(doc, console)
    plain = Console(soft_wrap=True)  # paths on one line each, whatever the terminal width
    d = doc["datasets"][0]
    mean = d["mean"]["values"]
    table = Table(title="True errors against the synthetic ground truth (mean over the subsequences, lower is better)")
    table.add_column("pose set")
    shown = [(k, label) for k, label in TRUE_COLUMNS if k in mean]
    for _, label in shown:
        table.add_column(label, justify="right")
    for pose in d["ranked"]:
        table.add_row(pose, *("n/a" if mean[k].get(pose) is None else f"{mean[k][pose]:.4g}" for k, _ in shown))
    console.print(table)
    demo = doc["demo"]
    for label, sel in d["selection"].items():
        picks = ", ".join(f"{sub}: {w}" for sub, w in sel["subsequences"].items())
        plain.print(f"selection ({sel.get('rule', 'spread')} rule, {label}): {picks}; extrinsics from "
                    f"{sel['extrinsics_from']}", highlight=False)
    gt = d.get("ground_truth") or {}
    acc = gt.get("vote_accuracy") or {}
    if acc.get("total"):
        plain.print(f"the vote picked the truly best pose set in {acc['hits']}/{acc['total']} subsequences",
                    highlight=False)
    for s in demo["skipped"]:
        plain.print(f"skipped optimizer {s['optimizer']}: {s['reason']}", highlight=False, markup=False)
    t = demo["timings"]
    beside = (f" with {t['metric_batches_beside']} metric batches of original and ground truth beside them"
              if t.get("metric_batches_beside") else "")
    plain.print(f"time: {t['total_s']:.0f} s (scene {t['convert_s']:.0f} s, optimizers {t['optimize_s']:.0f} s"
                f"{beside}, bench {t['bench_s']:.0f} s; {doc['stats']['computed']} metric results computed, "
                f"{doc['stats']['cached']} reused)", highlight=False)
    files = doc["files"]
    plain.print(f"scene: {demo['scene']}\nleaderboard: {files['leaderboard_md']} (also .csv, .json)\n"
                f"vote: {files['vote_md']}, selection: {files['selection']}"
                + (f"\nplots: {Path(files['plots'][0]).parent}" if files.get("plots") else ""),
                highlight=False, markup=False)


@click.command()
@click.option("--quick", is_flag=True, help="The tiny scene and short optimizer configs (a few minutes).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder [default: demo/, or demo-quick/ with --quick].")
@click.option("--executor", type=click.Choice(["process", "sequential", "ray"]), default="process",
              show_default=True, help="Where the jobs run (as `drivepose bench`).")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Parallel jobs [default: one per core].")
@click.option("--address", default=None, help="Ray cluster address (with --executor ray).")
@cache_dir_option
@click.option("--json", "as_json", is_flag=True, help="Print the leaderboard document (with a `demo` section).")
def demo(quick, out, executor, workers, address, cache_dir, as_json):
    """Synthetic scene -> every optimizer -> bench: leaderboard, vote, selection, plots and true errors."""
    from drivepose.errors import ConfigError
    from drivepose.parallel.executors import make_executor

    budget = "quick" if quick else "full"
    hidden = os.environ.get("DRIVEPOSE_DEMO_BUDGET")
    if hidden:
        if hidden not in BUDGETS:
            raise ConfigError(f"unknown demo budget {hidden!r}", "environment variable DRIVEPOSE_DEMO_BUDGET",
                              f"use one of {', '.join(BUDGETS)} or unset it")
        budget = hidden
    out = out or Path("demo-quick" if budget != "full" else "demo")
    reporter = make_progress()
    with make_executor(executor, workers, address, progress=reporter) as jobs_executor:
        doc = run_demo(out, budget, jobs_executor, reporter, cache_dir)
    if as_json:
        emit_json(doc)
    else:
        print_summary(doc)
