"""`run_bench`: convert (if asked), optimize what has no result yet, score every (subsequence, pose set, metric),
then build the leaderboard, the vote, the `selected` pose sets, the ground-truth columns and the plots.

```python
from drivepose.bench.runner import run_bench
from drivepose.bench.spec import load_bench_file

doc = run_bench(load_bench_file("bench.yaml"), progress)     # the leaderboard document (also written to out/)
doc["stats"]["computed"], doc["datasets"][0]["vote"]
```
Stages, each with a progress bar and an ETA: `convert` (adapter datasets whose scene folder holds no scene yet),
`optimize` (an optimizer entry whose pose set is not in the scene yet; `drivepose.optimization.run_optimizer`, which
resumes from the run folder's checkpoints), `metrics` (one job per (scene, subsequence, pose set, metric),
`drivepose.evaluation.runner`, results stored under SCENE/results/, or in the cache folder (`cache_dir`,
`DRIVEPOSE_CACHE_DIR`; `drivepose.evaluation.store`), keyed by the pose set's content, the metric config and the
subsequence bounds), then the cheap in-process steps (true errors, tables, vote, selection, plots).
So an interrupted bench resumes and a rerun computes only what changed.

Jobs are independent items handed to an `Executor` (`drivepose.parallel.executors`; `SequentialExecutor` by default
here, a process pool by default in the CLI): `map(fn, jobs)` yields `(job, result)` as jobs finish, in any order.
`fn` is a module-level function bound to a picklable `JobContext`: it carries the metrics as prepared here
(plugin class, config, config hash), so a worker never rebuilds them from the code or a config file on disk, and it
re-opens scenes lazily in the process that runs it. Each `MetricJob` carries its cache key, computed here once
(metric config hash, pose set content hash; the subsequence bounds come with the scene): a worker that would see
another key (a pose set rewritten mid-run) stops with an error instead of storing a result under it. In a worker,
`context.progress` reports to the parent's display (`drivepose.parallel.relay`). A parallel executor gets only the
metric jobs without a stored result (probed here), grouped into one `MetricBatch` per (scene, subsequence, pose
set), all handed to the executor at once (see `_metric_results`).
"""
from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from ..errors import ConfigError, DriveposeError
from ..evaluation import runner as evaluation_runner
from ..parallel.executors import Executor, ProcessExecutor, RayExecutor, SequentialExecutor
from ..progress import NullProgress, Progress
from .leaderboard import MetricInfo, ScoreTable, family_of, summary_document, table_document
from .spec import BASELINE, SELECTED, BenchSpec, DatasetEntry, OptimizerEntry, safe_name

FORMAT = "drivepose-bench"
FORMAT_VERSION = 1


# --- jobs and executors --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OptimizerJob:
    dataset: str
    scene_path: str
    entry: OptimizerEntry
    subsequences: Any  # the spec given to the optimizer

    @property
    def label(self) -> str:
        return f"{self.entry.name} ({self.entry.method}) on {Path(self.scene_path).name}"


@dataclass(frozen=True)
class MetricJob:
    dataset: str
    scene_path: str
    subsequence: str  # id, or 'all' for a scene without subsequences
    pose_set: str
    metric: str
    config_hash: str = ""  # the metric's config hash as the bench computed it ("": not checked)
    pose_set_hash: str = ""  # the pose set's content hash as the bench computed it ("": not checked)

    @property
    def label(self) -> str:
        return f"{self.metric} on {Path(self.scene_path).name}/{self.subsequence}/{self.pose_set}"


class JobContext:
    """What jobs need: metric selection and configs, force flag, progress, the cache folder. Picklable: the metrics
    prepared in this process travel with it (without their instances), opened scenes are rebuilt on first use where
    a job runs, and the progress becomes the relay of the job running there
    (`drivepose.parallel.relay.WorkerProgress`). The cache folder is resolved here (`$DRIVEPOSE_CACHE_DIR` when
    `cache_dir` is None), so workers with another environment store where this process does."""

    def __init__(self, metrics: Any, metric_config: Path | None, metric_overrides: Sequence[str], force: bool,
                 progress: Progress | None = None, cache_dir: Path | str | None = None):
        from ..evaluation.store import resolve_cache_dir

        self.metric_spec = metrics
        self.metric_config = metric_config
        self.metric_overrides = list(metric_overrides)
        self.force = force
        self.cache_dir = resolve_cache_dir(cache_dir)
        self.progress = progress or NullProgress()
        self._scenes: dict[str, Any] = {}
        self._metrics: dict[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        import dataclasses

        state = dict(self.__dict__)
        metrics = None
        if self._metrics is not None:  # as prepared here: a worker must not re-read configs from disk
            metrics = {n: dataclasses.replace(pm, _instance=None) for n, pm in self._metrics.items()}
        state.update(_scenes={}, _metrics=metrics, progress=None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        from ..parallel.relay import WorkerProgress

        self.__dict__.update(state)
        self.progress = WorkerProgress()

    @property
    def metrics(self) -> dict[str, Any]:
        if self._metrics is None:
            prepared = evaluation_runner.prepare_metrics(self.metric_spec, self.metric_config, self.metric_overrides)
            self._metrics = {pm.name: pm for pm in prepared}
        return self._metrics

    def scene(self, path: str | Path) -> Any:
        from .. import open_scene

        key = str(Path(path).resolve())
        if key not in self._scenes:
            self._scenes[key] = open_scene(key)
        return self._scenes[key]

    def forget_scenes(self) -> None:
        self._scenes.clear()


class _JobProgress:
    """The context's progress for one job: the evaluation runner's "[1/1] metric on ..." line names the scene."""

    def __init__(self, progress: Progress, job: MetricJob):
        self._progress = progress
        self._job = job

    def task(self, description: str, total: float | None = None):
        return self._progress.task(description, total)

    def log(self, message: str) -> None:
        if message.startswith("[1/1] "):
            message = f"computing {self._job.label}"
        self._progress.log(message)


def _job_metric(job: MetricJob, context: JobContext) -> Any:
    """The prepared metric of `job`, checked against the config hash the bench planned the job with."""
    pm = context.metrics[job.metric]
    if job.config_hash and pm.config_hash != job.config_hash:
        raise DriveposeError(f"metric {job.metric!r} has config hash {pm.config_hash} here but the bench planned "
                             f"{job.config_hash}", f"job {job.label}",
                             "prepare the metrics (JobContext.metrics) before the context is sent to workers")
    return pm


def _expected_hashes(job: MetricJob) -> dict[str, str] | None:
    return {job.pose_set: job.pose_set_hash} if job.pose_set_hash else None


def _job_cache_dir(context: JobContext) -> Path | str:
    """The context's cache folder, or `IN_SCENE` when it has none (whatever a worker's environment says)."""
    from ..evaluation.store import IN_SCENE

    return context.cache_dir or IN_SCENE


def run_metric_job(job: MetricJob, context: JobContext) -> Any:
    """One metric on one (scene, subsequence, pose set): an `EvaluationResult` (stored or reused)."""
    scene = context.scene(job.scene_path)
    pm = _job_metric(job, context)
    subs = [job.subsequence] if job.subsequence != evaluation_runner.WHOLE_SCENE else "all"
    evaluation = evaluation_runner.run_evaluation(scene, [job.pose_set], [pm], subs,
                                                  _JobProgress(context.progress, job), force=context.force,
                                                  pose_set_hashes=_expected_hashes(job),
                                                  cache_dir=_job_cache_dir(context))
    return evaluation.results[0]


def run_optimizer_job(job: OptimizerJob, context: JobContext) -> dict[str, Any]:
    from ..optimization import run_optimizer

    e = job.entry
    context.progress.log(f"optimizing: {job.label}")
    return run_optimizer(job.scene_path, e.method, e.init, job.subsequences, e.config_file, e.overrides, e.name,
                         progress=context.progress, warn=context.progress.log)


@dataclass(frozen=True)
class MetricBatch:
    """The metric jobs of one (scene, subsequence, pose set), in metric order: a parallel executor runs them in one
    worker, one after the other, because they share that pose set's cached work (COLMAP triangulation, mesh)."""

    jobs: tuple[MetricJob, ...]

    @property
    def label(self) -> str:
        j = self.jobs[0]
        return f"{'+'.join(x.metric for x in self.jobs)} on {Path(j.scene_path).name}/{j.subsequence}/{j.pose_set}"


def run_metric_batch(batch: MetricBatch, context: JobContext) -> list[Any]:
    return [run_metric_job(job, context) for job in batch.jobs]


def plan_metric_jobs(dataset: str, scene: Any, sub_ids: Sequence[str], pose_sets: Sequence[str],
                     prepared: Sequence[Any]) -> list[MetricJob]:
    """The metric jobs of one scene (metric-major order, as the bench runs them), each carrying its cache key:
    the metric's config hash and the pose set's content hash, computed here once."""
    pose_hashes = {pose: evaluation_runner.pose_set_hash(scene.pose_set(pose)) for pose in pose_sets}
    path = str(Path(scene.path).resolve())
    return [MetricJob(dataset, path, sub_id, pose, pm.name, pm.config_hash, pose_hashes[pose])
            for pm in prepared for sub_id in sub_ids for pose in pose_sets]


def metric_batches(jobs: Sequence[MetricJob]) -> list[MetricBatch]:
    """One `MetricBatch` per (scene, subsequence, pose set), in the order the jobs name them."""
    todo: dict[tuple[str, str, str], list[MetricJob]] = {}
    for job in jobs:
        todo.setdefault((job.scene_path, job.subsequence, job.pose_set), []).append(job)
    return [MetricBatch(tuple(v)) for v in todo.values()]


class _MustCompute(Exception):
    """Raised by the probe metric: the result is not stored yet."""


class _Probe:
    def evaluate(self, *args: Any, **kwargs: Any) -> Any:
        raise _MustCompute()


def probe_metric_job(job: MetricJob, context: JobContext) -> Any:
    """The stored result of `job` if the evaluation runner would reuse it, else None; computes nothing. The probe
    goes through `run_evaluation` itself (with a metric that refuses to evaluate), so it uses the runner's own
    cache key. Results that need no evaluation (metric unavailable, missing sensor kinds) come back as well."""
    import dataclasses

    if context.force:
        return None
    pm = dataclasses.replace(_job_metric(job, context), _instance=_Probe())
    subs = [job.subsequence] if job.subsequence != evaluation_runner.WHOLE_SCENE else "all"
    try:
        evaluation = evaluation_runner.run_evaluation(context.scene(job.scene_path), [job.pose_set], [pm], subs,
                                                      NullProgress(), pose_set_hashes=_expected_hashes(job),
                                                      cache_dir=_job_cache_dir(context))
    except _MustCompute:
        return None
    return evaluation.results[0]


def _metric_results(executor: Executor, context: JobContext, jobs: Sequence[MetricJob],
                    progress: Progress) -> Iterator[tuple[MetricJob, Any]]:
    """(job, result) for every metric job, as they finish.

    In-process executors get the jobs one by one. Parallel ones get only what is not stored yet (probed here, so
    a rerun starts no worker), as `MetricBatch`es per (scene, subsequence, pose set), all at once: the caches
    that batches of one scene share (COLMAP features and matches of the scene's images) are built under a file
    lock by whichever worker asks first while the others wait for it (`drivepose_metrics._cache.exclusive`)."""
    if executor.in_process:
        yield from executor.map(functools.partial(run_metric_job, context=context), jobs)
        return
    todo: list[MetricJob] = []
    for job in jobs:
        stored = probe_metric_job(job, context)
        if stored is not None:
            yield job, stored
        else:
            todo.append(job)
    batches = metric_batches(todo)
    fn = functools.partial(run_metric_batch, context=context)
    for batch, results in executor.map(fn, batches):
        for job, result in zip(batch.jobs, results):
            if not result.cached:
                progress.log(f"computed {job.label} ({result.wall_time_s:.1f} s)")
            yield job, result


# --- stages --------------------------------------------------------------------------------------------------
def _eta(remaining: dict[str, int], seconds: dict[str, list[float]]) -> float | None:
    """Remaining jobs x mean computed time of their metric (all computed jobs when a metric has none yet)."""
    every = [s for v in seconds.values() for s in v]
    if not every:
        return None
    overall = sum(every) / len(every)
    return sum(n * (sum(seconds[m]) / len(seconds[m]) if seconds.get(m) else overall) for m, n in remaining.items())


def _convert(datasets: Sequence[DatasetEntry], progress: Progress) -> dict[str, list[Path]]:
    from ..plugins import create_plugin

    out: dict[str, list[Path]] = {}
    todo = []
    for d in datasets:
        if d.adapter is None:
            out[d.name] = [Path(p) for p in d.scenes]
            continue
        adapter = create_plugin("adapter", d.adapter, overrides=d.adapter_overrides)
        names = list(d.scene_names) or adapter.scenes(d.source)
        out[d.name] = []
        for name in names:
            path = Path(d.root) / safe_name(name)
            out[d.name].append(path)
            if not (path / "scene.json").is_file():
                todo.append((adapter, d, name, path))
    if todo:
        with progress.task("convert", total=len(todo)) as task:
            for adapter, d, name, path in todo:
                progress.log(f"converting {d.adapter} scene {name} into {path}")
                adapter.convert(d.source, name, path, progress)
                task.advance(1)
    return out


@dataclass
class _ScenePlan:
    dataset: str
    path: Path
    scene: Any
    label: str
    to_run: list[OptimizerEntry] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    has_reference: bool = False
    subsequences: list[Any] = field(default_factory=list)  # Subsequence objects, or [None] for the whole scene

    @property
    def sub_ids(self) -> list[str]:
        return [s.id if s is not None else evaluation_runner.WHOLE_SCENE for s in self.subsequences]


def _columns(spec: BenchSpec, scenes: Sequence[Any]) -> tuple[list[str], list[OptimizerEntry], bool]:
    """Pose set columns (baseline first), optimizer entries (explicit + implicit by plugin name), reference shown?"""
    from ..plugins import plugin_names

    include_reference = spec.include_reference
    names: list[str] = []
    for n in spec.poses:
        if n == "all":  # the pose sets every scene has
            pool = sorted(set.intersection(*(set(s.pose_sets()) for s in scenes)))
            names += [p for p in pool if p not in (SELECTED, spec.reference)]
        elif n == spec.reference:
            include_reference = True
        else:
            names.append(n)
    if SELECTED in names:
        raise ConfigError(f"pose set {SELECTED!r} is written by the bench and cannot be one of its pose sets",
                          "--poses", "score it with `drivepose evaluate --poses selected`")
    entries = {e.name: e for e in spec.optimizers}
    for e in spec.optimizers:
        if e.name not in names:
            names.append(e.name)
    names = list(dict.fromkeys([BASELINE] + names))
    optimizer_plugins: list[str] | None = None
    for n in names:
        if n in entries:
            continue
        missing = [s for s in scenes if n not in s.pose_sets()]
        if not missing:
            continue
        if optimizer_plugins is None:
            optimizer_plugins = plugin_names("optimizer")
        if n in optimizer_plugins:
            entries[n] = OptimizerEntry(n, n)
            continue
        import difflib

        available = sorted(set(missing[0].pose_sets()) | set(optimizer_plugins))
        close = difflib.get_close_matches(n, available, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise DriveposeError(f"scene has no pose set {n!r} and no optimizer is called so", str(missing[0].path),
                             f"{hint}pose sets: {', '.join(missing[0].pose_sets())}; optimizers: "
                             f"{', '.join(optimizer_plugins)}")
    return names, [entries[n] for n in names if n in entries], include_reference


def _scene_label(scene: Any, used: set[str]) -> str:
    label = scene.name
    i = 2
    while label in used:
        label = f"{scene.name}#{i}"
        i += 1
    used.add(label)
    return label


def _check_existing(entry: OptimizerEntry, scene: Any, log: Callable[[str], None]) -> None:
    """Warn when the pose set of an optimizer entry exists but was made with another method or config."""
    from ..config import config_hash
    from ..optimization import optimizer_config

    meta = scene.pose_set(entry.name).metadata or {}
    if meta.get("method") and meta.get("method") != entry.method:
        log(f"warning: pose set {entry.name!r} of {scene.path} was made by {meta.get('method')!r}, not "
            f"{entry.method!r}; it is scored as it is (delete it to rerun)")
        return
    try:
        _, config = optimizer_config(entry.method, entry.config_file, entry.overrides)
    except DriveposeError:
        return
    if meta.get("config_hash") and meta.get("config_hash") != config_hash(config):
        log(f"warning: pose set {entry.name!r} of {scene.path} was made with another {entry.method} config; it is "
            f"scored as it is (delete SCENE/pose_sets/{entry.name} and SCENE/runs/{entry.name} to rerun)")


# --- the bench -----------------------------------------------------------------------------------------------
def run_bench(spec: BenchSpec, progress: Progress | None = None, executor: Executor | None = None,
              cache_dir: Path | str | None = None) -> dict[str, Any]:
    """Run the benchmark `spec`; write leaderboard/vote/selection files and plots into `spec.out`; return the
    leaderboard document (the JSON written to `out/leaderboard.json`). Metric caches and results go to the
    scenes' stores (`drivepose.evaluation.store`: in `cache_dir`, else `$DRIVEPOSE_CACHE_DIR`, else the scene)."""
    progress = progress or NullProgress()
    executor = executor or SequentialExecutor()
    started = time.perf_counter()
    context = JobContext(spec.metrics, spec.metric_config, spec.metric_overrides, spec.force, progress, cache_dir)
    prepared = _prepare_metrics(context)
    plan = _plan(spec, context, progress)
    optimizer_runs = _run_optimizers(plan, context, executor, progress)
    plan.find_references()
    scores = _score(plan, prepared, context, executor, progress)
    tables = _leaderboards(plan, prepared, scores, progress)
    doc = _document(plan, context, tables, optimizer_runs, scores, executor)
    _write_outputs(doc, spec, plan.scenes, progress)
    doc["stats"]["wall_time_s"] = round(time.perf_counter() - started, 3)
    return _write_leaderboard(doc, spec)


@dataclass
class _BenchPlan:
    """What the bench scores: its scenes, the pose set columns, whether the reference is shown; the warnings."""

    spec: BenchSpec
    scenes: list[_ScenePlan]
    columns: list[str]
    include_reference: bool
    warnings: list[str] = field(default_factory=list)

    @property
    def shown(self) -> list[str]:
        """The leaderboard's pose set columns: the scored ones, then the reference if it is shown."""
        return list(self.columns) + ([self.spec.reference] if self.include_reference else [])

    def scored(self, scene: _ScenePlan) -> list[str]:
        """The pose sets scored on `scene`: the columns, and the reference where the scene has it (correlations)."""
        reference = self.spec.reference
        return list(self.columns) + ([reference] if scene.has_reference and reference not in self.columns else [])

    def find_references(self) -> None:
        """Note which scenes have the reference pose set (once the optimizers have written theirs)."""
        for scene in self.scenes:
            scene.has_reference = self.spec.reference in scene.scene.pose_sets()


@dataclass
class _Scores:
    """The metric results by (scene path, subsequence, pose set, metric), with the job counts."""

    results: dict[tuple[str, str, str, str], Any] = field(default_factory=dict)
    jobs: int = 0
    computed: int = 0
    cached: int = 0


@dataclass
class _Tables:
    """The per-dataset leaderboard documents and the metrics they show (proxy ones, true errors)."""

    proxy: dict[str, MetricInfo]
    truth: dict[str, MetricInfo]
    datasets: list[dict[str, Any]] = field(default_factory=list)


def _prepare_metrics(context: JobContext) -> list[Any]:
    """The bench's metrics, prepared once here: unknown metric names fail before any work."""
    prepared = list(context.metrics.values())
    if not prepared:
        raise ConfigError("no metric to run", "metrics", "name metrics or use all")
    return prepared


def _plan(spec: BenchSpec, context: JobContext, progress: Progress) -> _BenchPlan:
    """Convert adapter datasets, open every scene, name the columns and what each scene must optimize."""
    scenes = _open_scenes(spec, _convert(spec.datasets, progress), context)
    columns, entries, include_reference = _columns(spec, [p.scene for p in scenes])
    plan = _BenchPlan(spec, scenes, columns, include_reference)

    def warn(message: str) -> None:
        plan.warnings.append(message)
        progress.log(message)

    for scene in scenes:
        scene.subsequences = list(evaluation_runner.select_subsequences(scene.scene, spec.subsequences)) or [None]
        for e in entries:
            if e.name in scene.scene.pose_sets():
                scene.reused.append(e.name)
                _check_existing(e, scene.scene, warn)
            else:
                scene.to_run.append(e)
    return plan


def _open_scenes(spec: BenchSpec, paths: dict[str, list[Path]], context: JobContext) -> list[_ScenePlan]:
    """One `_ScenePlan` per scene folder of every dataset, each with a label unique in the bench."""
    scenes: list[_ScenePlan] = []
    labels: set[str] = set()
    for d in spec.datasets:
        for p in paths[d.name]:
            scene = context.scene(p)
            scenes.append(_ScenePlan(d.name, Path(scene.path).resolve(), scene, _scene_label(scene, labels)))
    if not scenes:
        raise ConfigError("the benchmark has no scenes", "datasets", "add scene folders")
    return scenes


def _run_optimizers(plan: _BenchPlan, context: JobContext, executor: Executor,
                    progress: Progress) -> list[dict[str, Any]]:
    """Run the optimizer entries whose pose set a scene lacks; reopen the scenes they wrote to. Returns one record
    (scene, pose set, method, wall time) per run."""
    spec = plan.spec
    jobs = [OptimizerJob(p.dataset, str(p.path), e, e.subsequences if e.subsequences is not None else
                         spec.subsequences) for p in plan.scenes for e in p.to_run]
    runs: list[dict[str, Any]] = []
    if not jobs:
        return runs
    parallel = not executor.in_process
    with progress.task("optimize", total=len(jobs)) as task:
        if parallel:  # the workers' progress is relayed here by executors given a progress
            progress.log(f"optimizing {len(jobs)} pose set(s) with the {executor.name} executor: "
                         + ", ".join(j.label for j in jobs))
        for job, summary in executor.map(functools.partial(run_optimizer_job, context=context), jobs):
            runs.append({"scene": job.scene_path, "pose_set": job.entry.name, "method": job.entry.method,
                         "wall_time_s": summary["wall_time_s"]})
            if parallel:
                progress.log(f"optimized {job.label} in {summary['wall_time_s']:.0f} s")
            task.advance(1)
    context.forget_scenes()
    for scene in plan.scenes:
        scene.scene = context.scene(scene.path)
    return runs


def _score(plan: _BenchPlan, prepared: Sequence[Any], context: JobContext, executor: Executor,
           progress: Progress) -> _Scores:
    """Run (or reuse) every metric job: (scene, subsequence, pose set, metric), the reference too where a scene has
    it, each with its cache key computed here, once."""
    metric_jobs = [job for p in plan.scenes
                   for job in plan_metric_jobs(p.dataset, p.scene, p.sub_ids, plan.scored(p), prepared)]
    scores = _Scores(jobs=len(metric_jobs))
    seconds: dict[str, list[float]] = {}
    remaining: dict[str, int] = {}
    for j in metric_jobs:
        remaining[j.metric] = remaining.get(j.metric, 0) + 1
    with progress.task("metrics", total=len(metric_jobs)) as task:
        for job, result in _metric_results(executor, context, metric_jobs, progress):
            scores.results[(job.scene_path, job.subsequence, job.pose_set, job.metric)] = result
            remaining[job.metric] -= 1
            if result.cached:
                scores.cached += 1
            else:
                scores.computed += 1
                seconds.setdefault(job.metric, []).append(result.wall_time_s)
            eta = _eta(remaining, seconds)
            if eta is not None:  # jobs run `parallelism` at a time
                eta /= executor.parallelism
            task.advance(1, computed=scores.computed, reused=scores.cached,
                         **({"eta_s": round(eta, 1)} if eta is not None and scores.computed else {}))
    return scores


def _leaderboards(plan: _BenchPlan, prepared: Sequence[Any], scores: _Scores, progress: Progress) -> _Tables:
    """Per dataset: the score table (proxy metrics, true errors where there is a reference), the vote and the
    `selected` pose sets."""
    from .truth import true_metrics

    spec = plan.spec
    proxy = {pm.name: MetricInfo(pm.name, pm.unit, pm.higher_is_better, family_of(pm.name, pm.cls), "proxy")
             for pm in prepared}
    tables = _Tables(proxy, true_metrics(spec.rotation_weight_m_per_deg, spec.true_error))
    with progress.task("leaderboard", total=len(spec.datasets)) as task:
        for d in spec.datasets:
            tables.datasets.append(_dataset_document(plan, d, tables, scores, progress))
            task.advance(1)
    return tables


def _dataset_document(plan: _BenchPlan, dataset: DatasetEntry, tables: _Tables, scores: _Scores,
                      progress: Progress) -> dict[str, Any]:
    """The leaderboard document of one dataset, with its vote, selection and ground-truth section."""
    spec = plan.spec
    scenes = [p for p in plan.scenes if p.dataset == dataset.name]
    any_reference = any(p.has_reference for p in scenes)
    metrics = {**tables.proxy, **(tables.truth if any_reference else {})}
    values, reasons, truth = _dataset_values(plan, scenes, tables.proxy, scores)
    rows = [(p.label, sub_id) for p in scenes for sub_id in p.sub_ids]
    table = ScoreTable(dataset.name, metrics, plan.shown, rows, values, reasons, spec.reference)
    doc = table_document(table, BASELINE)
    doc["scenes"] = [{"label": p.label, "name": p.scene.name, "path": str(p.path), "subsequences": p.sub_ids,
                      "has_reference": p.has_reference, "optimized": [e.name for e in p.to_run],
                      "reused": p.reused} for p in scenes]
    _vote_and_select(doc, table, scenes, tables.proxy, spec, progress)
    doc["ground_truth"] = (_ground_truth(doc, table, tables.proxy, truth, spec, tables.truth) if any_reference
                           else None)
    return doc


def _dataset_values(plan: _BenchPlan, scenes: Sequence[_ScenePlan], proxy: dict[str, MetricInfo],
                    scores: _Scores) -> tuple[dict, dict, dict]:
    """The cells of these scenes' rows, keyed (label, subsequence, pose set, metric): proxy values from the metric
    results, with the reason of each missing one, and the true errors where a scene has the reference (also
    returned by (label, subsequence, pose set))."""
    from .truth import true_errors

    spec = plan.spec
    values: dict[tuple[str, str, str, str], float | None] = {}
    reasons: dict[tuple[str, str, str, str], str] = {}
    truth: dict[tuple[str, str, str], dict[str, float | None]] = {}
    for p in scenes:
        for sub, sub_id in zip(p.subsequences, p.sub_ids):
            for pose in plan.scored(p):
                for m in proxy:
                    r = scores.results[(str(p.path), sub_id, pose, m)]
                    values[(p.label, sub_id, pose, m)] = r.value
                    if r.value is None and r.reason:
                        reasons[(p.label, sub_id, pose, m)] = r.reason
                if p.has_reference:
                    errs = true_errors(p.scene, p.scene.pose_set(pose), p.scene.pose_set(spec.reference), sub,
                                       spec.rotation_weight_m_per_deg, spec.true_error)
                    truth[(p.label, sub_id, pose)] = errs
                    for k, v in errs.items():
                        values[(p.label, sub_id, pose, k)] = v
    return values, reasons, truth


def _document(plan: _BenchPlan, context: JobContext, tables: _Tables, optimizer_runs: list[dict[str, Any]],
              scores: _Scores, executor: Executor) -> dict[str, Any]:
    """The leaderboard document: what ran (spec, versions, metrics, executor), the datasets' tables and the summary."""
    from .. import __version__
    from ..config import git_commit

    spec, shown, proxy = plan.spec, plan.shown, tables.proxy
    all_metrics = dict(proxy)
    if any(d["ground_truth"] for d in tables.datasets):
        all_metrics.update(tables.truth)
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "name": spec.name, "out": str(spec.out),
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "drivepose_version": __version__,
            "git_commit": git_commit(), "spec": spec.to_dict(),
            "metrics": {m: {**i.to_dict(), **({"config_hash": context.metrics[m].config_hash,
                                               "unavailable": context.metrics[m].unavailable} if m in proxy else {})}
                        for m, i in all_metrics.items()},
            "pose_sets": shown, "ranked": [c for c in shown if c != spec.reference], "baseline": BASELINE,
            "reference": spec.reference if any(p.has_reference for p in plan.scenes) else None,
            "include_reference": plan.include_reference,
            "datasets": tables.datasets,
            "summary": summary_document(tables.datasets, shown, spec.reference, all_metrics),
            "warnings": plan.warnings,
            "stats": {"scenes": len(plan.scenes), "optimizers_run": len(optimizer_runs),
                      "optimizers_reused": sum(len(p.reused) for p in plan.scenes), "optimizer_runs": optimizer_runs,
                      "metric_jobs": scores.jobs, "computed": scores.computed, "cached": scores.cached,
                      "executor": executor.describe()}}


def _write_leaderboard(doc: dict[str, Any], spec: BenchSpec) -> dict[str, Any]:
    """Write `out/leaderboard.json`, after every other file of the bench; return the document (JSON-able)."""
    from ..atomic import write_json

    write_json(Path(spec.out) / "leaderboard.json", evaluation_runner.jsonable(doc))
    return evaluation_runner.jsonable(doc)


def _vote_and_select(doc: dict[str, Any], table: ScoreTable, plans: Sequence[_ScenePlan],
                     proxy: dict[str, MetricInfo], spec: BenchSpec, progress: Progress) -> None:
    from .vote import BENCH_METHOD, build_selected, extrinsics_winner, select_winner

    candidates = table.ranked
    votes = []
    selection = {}
    for plan in plans:
        winners: dict[str, str] = {}
        close: dict[str, list[str]] = {}  # subsequence -> the winner and its contenders within the tolerance
        tallies = []
        for sub_id in plan.sub_ids:
            row = (plan.label, sub_id)
            values = {c: {m: table.value(row, c, m) for m in proxy} for c in candidates}
            v = select_winner(values, proxy, candidates, spec.select_rule, BASELINE, spec.close_tolerance)
            votes.append({"scene": plan.label, "subsequence": sub_id, **v.to_dict()})
            winners[sub_id] = v.winner
            tallies.append(v.votes)
            if v.too_close:
                close[sub_id] = [v.winner, *v.too_close]
        ext = extrinsics_winner(list(winners.values()), tallies, candidates, BASELINE)
        entry: dict[str, Any] = {"pose_set": SELECTED, "rule": spec.select_rule, "extrinsics_from": ext,
                                 "subsequences": winners, "too_close_to_call": close, "written": False, "path": None}
        if spec.select and not _pose_sets_writable(plan.scene):
            entry["not_written"] = "the scene is read-only (the choice is in selection.json)"
            progress.log(f"warning: pose set {SELECTED!r} not written: {plan.scene.path} is read-only; "
                         "the choice is in selection.json (pass --no-select to skip it)")
        elif spec.select:
            scene = plan.scene
            ps = build_selected(scene, winners, ext, SELECTED, BASELINE, {"bench": spec.name})
            if SELECTED in scene.pose_sets():
                old = scene.pose_set(SELECTED)
                if (old.metadata or {}).get("method") != BENCH_METHOD:
                    raise DriveposeError(f"pose set {SELECTED!r} exists and was not written by drivepose bench",
                                         str(scene.path / "pose_sets" / SELECTED),
                                         "rename or delete it, or pass --no-select")
                same = (evaluation_runner.pose_set_hash(old) == evaluation_runner.pose_set_hash(ps)
                        and old.metadata == ps.metadata)
            else:
                same = False
            if not same:
                scene.write_pose_set(ps, overwrite=True)
                entry["written"] = True
                progress.log(f"wrote pose set {SELECTED!r} of {scene.path}: extrinsics of {ext}, "
                             + ", ".join(f"{k}: {w}" for k, w in winners.items()))
            entry["path"] = str(scene.path / "pose_sets" / SELECTED)
        selection[plan.label] = entry
    doc["vote"] = votes
    doc["selection"] = selection


def _pose_sets_writable(scene: Any) -> bool:
    """Whether pose sets can be added to `scene` (a read-only dataset is scored with a cache folder)."""
    import os

    folder = Path(scene.path) / "pose_sets"
    return os.access(folder if folder.is_dir() else scene.path, os.W_OK)


def _ground_truth(doc: dict[str, Any], table: ScoreTable, proxy: dict[str, MetricInfo],
                  truth: dict[tuple[str, str, str], dict[str, float | None]], spec: BenchSpec,
                  truth_infos: dict[str, MetricInfo]) -> dict[str, Any]:
    """How the proxy metrics follow the true errors (rank correlations) and how often the selection and each metric
    pick the truly best pose set; adds `truly_best`, `truly_best_by` and `true_error_of_winner` to the votes of
    `doc`."""
    from .truth import LIDAR_ERROR, PIXEL_ERROR, TRUE_ERROR, TRULY_BEST, TRULY_BEST_DEFINITIONS

    pool = list(dict.fromkeys(table.ranked + [spec.reference]))
    rows = [r for r in table.rows if (r[0], r[1], spec.reference) in truth]

    def column(name: str) -> Callable[[tuple[str, str], str], float | None]:
        return lambda row, pose: (truth.get((row[0], row[1], pose)) or {}).get(name)

    by_column = {c: {m: _correlation(table, rows, pool, m, info, column(c)) for m, info in proxy.items()}
                 for c in (TRUE_ERROR, PIXEL_ERROR, LIDAR_ERROR)}
    correlation = by_column[TRUE_ERROR]
    hits, total, metric_hits, by_definition = _vote_accuracy(doc, table, rows, proxy, truth)
    return {"reference": spec.reference, "definition": truth_infos[TRUE_ERROR].description,
            "truly_best": {"definition": TRULY_BEST, "columns": list(TRULY_BEST_DEFINITIONS[TRULY_BEST])},
            "mode": spec.true_error, "rotation_weight_m_per_deg": spec.rotation_weight_m_per_deg,
            "pose_sets": pool, "correlation": correlation, "correlation_by_true_error": by_column,
            "vote_accuracy": {"hits": hits, "total": total, "rate": hits / total if total else None},
            "vote_accuracy_by_definition": by_definition, "metric_accuracy": metric_hits}


def _correlation(table: ScoreTable, rows: Sequence[tuple[str, str]], pool: Sequence[str], metric: str,
                 info: MetricInfo, err: Callable[[tuple[str, str], str], float | None]) -> dict[str, Any]:
    """Spearman correlation of `metric` with the true error over every (row, pose set), and its mean within rows."""
    from .truth import spearman

    xs, ys = [], []
    within = []
    for row in rows:
        rx, ry = [], []
        for pose in pool:
            v, e = table.value(row, pose, metric), err(row, pose)
            if v is not None and e is not None:
                rx.append(v)
                ry.append(e)
        xs += rx
        ys += ry
        w = spearman(rx, ry)
        if w["rho"] is not None:
            within.append(w["rho"])
    c = spearman(xs, ys)
    sign = "-" if info.higher_is_better else "+"
    c.update(expected_sign=sign,
             agrees=None if c["rho"] is None else bool(c["rho"] * (1 if sign == "+" else -1) > 0),
             within_subsequence_mean=(sum(within) / len(within)) if within else None,
             within_subsequences=len(within))
    return c


def _vote_accuracy(doc: dict[str, Any], table: ScoreTable, rows: Sequence[tuple[str, str]],
                   proxy: dict[str, MetricInfo], truth: dict[tuple[str, str, str], dict[str, float | None]]
                   ) -> tuple[int, int, dict[str, dict[str, int]], dict[str, dict[str, int]]]:
    """(hits, rows with a true error, per-metric hits and totals, hits per truly-best definition): how often the
    selection's winner, and each metric's winners, are a truly best candidate (`drivepose.bench.truth.truly_best`)."""
    from .truth import TRUE_ERROR, TRULY_BEST, TRULY_BEST_DEFINITIONS, truly_best

    candidates = table.ranked
    votes = {(v["scene"], v["subsequence"]): v for v in doc["vote"]}
    hits = total = 0
    metric_hits = {m: {"hits": 0, "total": 0} for m in proxy}
    by_definition = {d: {"hits": 0, "total": 0} for d in TRULY_BEST_DEFINITIONS}
    for row in rows:
        errors = {c: truth[(row[0], row[1], c)] for c in candidates if (row[0], row[1], c) in truth}
        best_by = {d: truly_best(errors, d) for d in TRULY_BEST_DEFINITIONS}
        best = best_by[TRULY_BEST]
        if not best:
            continue
        v = votes[row]
        v["truly_best"] = "/".join(best)
        v["truly_best_by"] = {d: "/".join(b) for d, b in best_by.items()}
        v["true_error_of_winner"] = errors.get(v["winner"], {}).get(TRUE_ERROR)
        v["true_errors_of_winner"] = errors.get(v["winner"], {})
        total += 1
        hits += v["winner"] in best
        for d, b in best_by.items():
            by_definition[d]["total"] += bool(b)
            by_definition[d]["hits"] += v["winner"] in b
        for m in proxy:
            if m in v["metric_winners"]:
                metric_hits[m]["total"] += 1
                metric_hits[m]["hits"] += any(w in best for w in v["metric_winners"][m])
    return hits, total, metric_hits, by_definition


def _write_outputs(doc: dict[str, Any], spec: BenchSpec, plans: Sequence[_ScenePlan], progress: Progress) -> None:
    """Write the resolved benchmark file, the leaderboard and vote tables, the selection and the plots into
    `spec.out`; record their paths in `doc["files"]` and `doc["plots"]`."""
    import yaml

    from .. import __version__
    from ..atomic import write_text
    from ..config import git_commit
    from .leaderboard import to_csv, to_markdown

    out = Path(spec.out)
    out.mkdir(parents=True, exist_ok=True)
    doc["files"] = {"leaderboard_json": str(out / "leaderboard.json"), "leaderboard_md": str(out / "leaderboard.md"),
                    "leaderboard_csv": str(out / "leaderboard.csv"), "vote_md": str(out / "vote.md"),
                    "vote_csv": str(out / "vote.csv"), "selection": str(out / "selection.json"),
                    "spec": str(out / "bench.yaml"), "plots": []}
    # The resolved benchmark, reusable as a benchmark file (`drivepose bench out/bench.yaml`).
    write_text(out / "bench.yaml", yaml.safe_dump({"drivepose_version": __version__, "git_commit": git_commit(),
                                                   "config": spec.to_file_dict()}, sort_keys=False,
                                                  allow_unicode=True))
    write_text(out / "leaderboard.md", to_markdown(doc))
    write_text(out / "leaderboard.csv", to_csv(doc))
    vote_csv, vote_md = _vote_tables(doc)
    write_text(out / "vote.csv", vote_csv)
    write_text(out / "vote.md", vote_md)
    write_text(out / "selection.json", json.dumps(evaluation_runner.jsonable(
        {d["name"]: d["selection"] for d in doc["datasets"]}), indent=2) + "\n")
    _write_plots(doc, spec, plans, progress)


def _vote_tables(doc: dict[str, Any]) -> tuple[str, str]:
    """vote.csv (one line per subsequence and candidate) and vote.md (one table per dataset)."""
    import csv
    import io

    from .leaderboard import vote_markdown

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["dataset", "scene", "subsequence", "rule", "winner", "decided_by", "too_close_to_call",
                "voting_metrics", "pose_set", "score", "votes", "rank_sum", "metrics_won", "truly_best"])
    md = []
    for d in doc["datasets"]:
        md += [f"## {d['name']}", "", vote_markdown(d["vote"])]
        for v in d["vote"]:
            for c in v["candidates"]:
                won = [m for m, ws in v["metric_winners"].items() if c in ws]
                w.writerow([d["name"], v["scene"], v["subsequence"], v["rule"], v["winner"], v["decided_by"],
                            " ".join(v["too_close"]), " ".join(v["voting_metrics"]), c, v["scores"].get(c),
                            v["votes"][c], v["rank_sum"][c], " ".join(won), v.get("truly_best", "")])
    return buf.getvalue(), f"# Selection: {doc['name']}\n\n" + "\n".join(md)


def _write_plots(doc: dict[str, Any], spec: BenchSpec, plans: Sequence[_ScenePlan], progress: Progress) -> None:
    """The PNG figures under `out/plots/` when `spec.plots` (skipped, with the reason, without matplotlib)."""
    doc["plots"] = {"written": [], "skipped": None}
    if not spec.plots:
        return
    from .plots import write_plots

    with progress.task("plots", total=None):
        try:
            written, reused = write_plots(doc, [(p.dataset, p.label, p.scene) for p in plans], Path(spec.out) / "plots",
                                          spec.reference)
        except ModuleNotFoundError as e:
            doc["plots"]["skipped"] = f"matplotlib is not installed ({e.name}): pip install 'drivepose[plots]'"
            progress.log(f"plots skipped: {doc['plots']['skipped']}")
        else:
            doc["plots"].update(written=[str(p) for p in written], reused=reused)
            doc["files"]["plots"] = [str(p) for p in written]


__all__ = ["run_bench", "Executor", "SequentialExecutor", "ProcessExecutor", "RayExecutor", "JobContext",
           "MetricJob", "MetricBatch", "OptimizerJob", "run_metric_job", "run_metric_batch", "run_optimizer_job",
           "probe_metric_job", "plan_metric_jobs", "metric_batches"]
