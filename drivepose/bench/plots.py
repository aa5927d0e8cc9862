"""PNG plots of a bench (matplotlib, `pip install 'drivepose[plots]'`), written under `out/plots/<dataset>/`:

- `change-<metric>.png`: per subsequence, the change of each pose set vs `original` in percent, signed so that up is
  better (green: improvement, red: regression, grey n/a: a value is missing), one panel per pose set, like the
  paper's per-sequence figures; the true-error columns get one too when ground truth is known;
- `trajectory-<scene>.png`: the rig trajectories in top view (x, y) before (`original`) and after (every pose set,
  `selected`, the reference dashed), and their position difference to the reference (to `original` without one)
  over time, subsequences shaded.

Figures are drawn with `matplotlib.figure.Figure` and the Agg canvas (the global backend is left alone). They are
redrawn only when their inputs changed (a hash in `plots/.inputs.json`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .leaderboard import relative_change
from .spec import BASELINE, SELECTED, safe_name

GREEN, RED, GREY = "#2e9e44", "#d23c3c", "#b0b0b0"


def _save(fig: Any, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from ..atomic import atomic_path

    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return path


def plot_changes(dataset: dict[str, Any], metric: str, info: dict[str, Any], path: Path,
                 baseline: str = BASELINE) -> Path | None:
    """Bars of the change vs `baseline` per subsequence, one panel per pose set; None when nothing to compare."""
    from matplotlib.figure import Figure

    poses = [c for c in dataset["ranked"] if c != baseline]
    if baseline not in dataset["columns"] or not poses or not dataset["rows"]:
        return None
    labels = [r["label"] for r in dataset["rows"]]
    width = max(5.0, 0.45 * len(labels) + 2.5)
    fig = Figure(figsize=(width, 1.9 * len(poses) + 1.0), constrained_layout=True)
    axes = fig.subplots(len(poses), 1, squeeze=False, sharex=True)[:, 0]
    x = np.arange(len(labels))
    arrow = "↑" if info["higher_is_better"] else "↓"
    for ax, pose in zip(axes, poses):
        changes = [relative_change(r["values"][metric].get(pose), r["values"][metric].get(baseline),
                                   info["higher_is_better"]) for r in dataset["rows"]]
        heights = [0.0 if c is None else c for c in changes]
        colors = [GREY if c is None else GREEN if c > 0 else RED if c < 0 else GREY for c in changes]
        ax.bar(x, heights, color=colors, width=0.75)
        for i, c in enumerate(changes):
            if c is None:
                ax.text(i, 0, "n/a", ha="center", va="bottom", fontsize=7, color="#555555")
        ax.axhline(0, color="black", linewidth=0.8)
        counts = dataset["improved"].get(metric, {}).get(pose)
        title = pose + (f"  (improved in {counts['improved']}/{counts['compared']})" if counts else "")
        ax.set_title(title, fontsize=9, loc="left")
        ax.set_ylabel("change %\n(up = better)", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels(labels, rotation=45 if len(labels) > 4 else 0, ha="right" if len(labels) > 4 else
                             "center", fontsize=8)
    unit = f" [{info['unit']}]" if info.get("unit") else ""
    fig.suptitle(f"{dataset['name']}: {metric} {arrow}{unit} vs {baseline}", fontsize=10)
    return _save(fig, path)


def plot_trajectories(scene: Any, pose_sets: Sequence[str], reference: str | None, path: Path,
                      subsequences: Sequence[Any] = (), title: str | None = None) -> Path:
    """Top view of the rig trajectories and their position difference to the reference (or `original`) over time."""
    from matplotlib.figure import Figure

    available = scene.pose_sets()
    names = [p for p in dict.fromkeys([BASELINE, *pose_sets, SELECTED]) if p in available and p != reference]
    base = scene.pose_set(BASELINE).trajectory
    t = base.timestamps_ns
    seconds = (t - t[0]) * 1e-9
    against = reference if reference in available else BASELINE
    ref_pos = scene.pose_set(against).T_world_from_rig(t, outside="clamp")[:, :3, 3]
    origin = ref_pos.mean(axis=0)
    fig = Figure(figsize=(11, 4.6), constrained_layout=True)
    top, diff = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.1, 1]})
    colors = {BASELINE: "#7f7f7f", SELECTED: "#9467bd"}
    palette = iter(["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#8c564b", "#e377c2", "#17becf", "#bcbd22"])
    if reference in available:
        top.plot(ref_pos[:, 0] - origin[0], ref_pos[:, 1] - origin[1], "k--", linewidth=1.2, label=reference)
    for name in names:
        color = colors.get(name) or next(palette, "#333333")
        pos = scene.pose_set(name).T_world_from_rig(t, outside="clamp")[:, :3, 3]
        width, z = (3.0, 1) if name == SELECTED else (1.2, 2)  # `selected` underneath the pose sets it copies
        top.plot(pos[:, 0] - origin[0], pos[:, 1] - origin[1], color=color, linewidth=width, label=name, zorder=z)
        if name != against:
            diff.plot(seconds, 100.0 * np.linalg.norm(pos - ref_pos, axis=1), color=color, linewidth=width,
                      label=name, zorder=z)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel(f"x {-origin[0]:+.1f} (m)")
    top.set_ylabel(f"y {-origin[1]:+.1f} (m)")
    top.set_title("rig trajectory, top view", fontsize=9)
    top.legend(fontsize=7)
    top.grid(alpha=0.3)
    for i, s in enumerate(subsequences):
        if s is None:
            continue
        a, b = (s.start_ns - t[0]) * 1e-9, (s.end_ns - t[0]) * 1e-9
        diff.axvspan(a, b, color="#000000", alpha=0.05 if i % 2 == 0 else 0.1, linewidth=0)
        diff.text((a + b) / 2, 1.0, s.id, transform=diff.get_xaxis_transform(), ha="center", va="bottom", fontsize=7)
    diff.set_xlabel("time (s)")
    diff.set_ylabel(f"position difference to {against} (cm)")
    diff.grid(alpha=0.3)
    if diff.lines:
        diff.legend(fontsize=7)
    fig.suptitle(title or scene.name, fontsize=10)
    return _save(fig, path)


def _inputs_hash(doc: dict[str, Any], scenes: Sequence[tuple[str, str, Any]]) -> str:
    from ..evaluation.runner import pose_set_hash

    fields = ("name", "columns", "ranked", "rows", "improved", "metrics")
    keep = [{k: d.get(k) for k in fields} for d in doc["datasets"]]
    hashes = {label: {p: pose_set_hash(scene.pose_set(p)) for p in scene.pose_sets()} for _, label, scene in scenes}
    from ..hashing import content_hash

    # through JSON: the document's values as written (anything unusual as text), whatever their Python types
    inputs = json.loads(json.dumps({"datasets": keep, "pose_sets": hashes, "metrics": doc["metrics"]}, default=str))
    return content_hash("plots", 1, inputs)


def write_plots(doc: dict[str, Any], scenes: Sequence[tuple[str, str, Any]], out_dir: Path,
                reference: str | None) -> tuple[list[Path], bool]:
    """Every plot of the bench document `doc`; `scenes` are (dataset, scene label, Scene). Returns the paths and
    whether they were reused (inputs unchanged). Raises ModuleNotFoundError without matplotlib."""
    import matplotlib  # noqa: F401 - fail early with the module name when it is missing

    from ..atomic import write_json

    out_dir = Path(out_dir)
    planned: list[tuple[Path, Any]] = []
    for d in doc["datasets"]:
        folder = out_dir / safe_name(d["name"])
        for m in d["metrics"]:
            info = doc["metrics"][m]
            planned.append((folder / f"change-{safe_name(m)}.png",
                            lambda path, d=d, m=m, info=info: plot_changes(d, m, info, path)))
        by_label = {label: scene for ds, label, scene in scenes if ds == d["name"]}
        for s in d["scenes"]:
            scene = by_label[s["label"]]
            subs = {x.id: x for x in scene.subsequences()}
            planned.append((folder / f"trajectory-{safe_name(s['label'])}.png",
                            lambda path, d=d, scene=scene, s=s, subs=subs: plot_trajectories(
                                scene, d["columns"], reference, path, [subs.get(i) for i in s["subsequences"]],
                                f"{d['name']}: {s['label']}")))
    key = _inputs_hash(doc, scenes)
    stamp = out_dir / ".inputs.json"
    try:
        previous = json.loads(stamp.read_text())
    except (OSError, ValueError):
        previous = {}
    if previous.get("hash") == key and all(Path(p).is_file() for p in previous.get("files", [])):
        return [Path(p) for p in previous["files"]], True
    written = []
    for path, draw in planned:
        result = draw(path)
        if result is not None:
            written.append(result)
    write_json(stamp, {"hash": key, "files": [str(p) for p in written]})
    return written, False


__all__ = ["plot_changes", "plot_trajectories", "write_plots"]
