"""Regenerate the result tables of benchmarks/README.md from the results files.

```
.venv/bin/python benchmarks/make_readme.py            # rewrite the generated sections in place
.venv/bin/python benchmarks/make_readme.py --check    # exit 1 when the README is not what the files give
```
Each section sits between `<!-- generated: NAME -->` and `<!-- end generated: NAME -->`; everything outside the
markers is kept as written. A section missing from the README is appended at its end. Every table says the command
that reproduces it and when, where and at which commit its numbers were measured; numbers over seeds are given as
the mean with the range over the seeds.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

from _common import BENCHMARKS, RESULTS

README = BENCHMARKS / "README.md"
PY = ".venv/bin/python benchmarks/"
METHOD_ORDER = {"moisst": 0, "soac": 1, "nerfacto": 2, "kiss-icp": 3}


def load(name: str, results: Path) -> list[dict[str, Any]]:
    path = results / f"{name}.json"
    return json.loads(path.read_text())["entries"] if path.is_file() else []


# --- formatting helpers -------------------------------------------------------------------------------------------
def num(x: float | None, digits: int = 2) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def signed(x: float | None) -> str:
    return "—" if x is None else f"{x:+.2f}"


def spread(values: list[float | None], digits: int = 2) -> str:
    """`mean (min–max)` over seeds; the value alone for one seed."""
    xs = [x for x in values if x is not None]
    if not xs:
        return "—"
    if len(xs) == 1:
        return num(xs[0], digits)
    return f"{num(sum(xs) / len(xs), digits)} ({num(min(xs), digits)}–{num(max(xs), digits)})"


def provenance(entries: list[dict[str, Any]]) -> str:
    """When, on what and at which commit a table's entries were measured."""
    days = sorted({e["date"][:10] for e in entries})
    when = days[0] if len(days) == 1 else f"{days[0]} to {days[-1]}"
    machines = []
    for e in entries:
        m = e["machine"]
        text = f"{m.get('cpu') or 'CPU model not recorded'}, {m.get('cores')} cores"
        if m.get("torch_threads"):
            text += f", {plural(m['torch_threads'], 'torch thread')}"
        text += f", GPU {m['gpu']}" if m.get("gpu") else ", no GPU"
        if text not in machines:
            machines.append(text)
    commits = []
    for e in entries:
        d = e["drivepose"]
        c = d["commit"][:10] + (" (uncommitted changes)" if d.get("dirty") else "")
        if c not in commits:
            commits.append(c)
    return f"Measured {when} on {'; '.join(machines)}; drivepose commit {', '.join(commits)}."


def notes(entries: list[dict[str, Any]], label: Callable[[dict[str, Any]], str]) -> list[str]:
    """One line per distinct note, naming the entries it belongs to."""
    by_note: dict[str, list[str]] = {}
    for e in entries:
        if e.get("note"):
            by_note.setdefault(e["note"], []).append(label(e))
    return [f"- {', '.join(labels)}: {note}" for note, labels in by_note.items()]


def plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


# --- accuracy -----------------------------------------------------------------------------------------------------
def level_key(level: str) -> tuple[float, float]:
    rotation, _, translation = level.partition(":")
    return float(rotation), float(translation)


def accuracy_rows(entries: list[dict[str, Any]]) -> list[list[str]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for e in entries:
        groups[(e["config"]["method"], e["config"]["level"])].append(e)
    rows = []
    for (method, level), group in sorted(groups.items(), key=lambda kv: (level_key(kv[0][1]),
                                                                          METHOD_ORDER.get(kv[0][0], 9), kv[0][0])):
        ok = [e["numbers"] for e in group if e["numbers"].get("status") != "failed"]
        failed = len(group) - len(ok)
        rot = [n["extrinsic_rotation_deg"] for n in ok]
        trans = [n["extrinsic_translation_cm"] for n in ok]
        rows.append([
            method, level.replace(":", "° / ") + " m", f"{len(ok)}" + (f" (+{failed} failed)" if failed else ""),
            spread([r["after"]["median"] for r in rot], 3), num(max((r["after"]["max"] for r in rot), default=None), 3),
            spread([t["after"]["median"] for t in trans]), num(max((t["after"]["max"] for t in trans), default=None)),
            f"{spread([n['ate_cm']['before'] for n in ok])} → {spread([n['ate_cm']['after'] for n in ok])}",
            num(max((n.get("rig_spread_deg") or 0.0 for n in ok), default=None)),
            spread([n["wall_s"] for n in ok], 0)])
    return rows


def per_seed_rows(entries: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    for e in sorted(entries, key=lambda e: (level_key(e["config"]["level"]), METHOD_ORDER.get(e["config"]["method"], 9),
                                            e["config"]["seed"])):
        c, n = e["config"], e["numbers"]
        if n.get("status") == "failed":
            rows.append([c["method"], c["level"], str(c["seed"]), f"failed: {n['failure']}", "", "", "", "", ""])
            continue
        r, t = n["extrinsic_rotation_deg"], n["extrinsic_translation_cm"]
        rows.append([c["method"], c["level"], str(c["seed"]),
                     f"{num(r['before']['median'])} → {num(r['after']['median'], 3)} ({num(r['after']['max'], 3)})",
                     f"{num(t['before']['median'], 1)} → {num(t['after']['median'])} ({num(t['after']['max'])})",
                     f"{num(n['ate_cm']['before'])} → {num(n['ate_cm']['after'])}",
                     "yes" if n.get("every_camera_better") else "no", num(n["wall_s"], 0), e["date"][:10]])
    return rows


def run_notes(entries: list[dict[str, Any]]) -> list[str]:
    """The entries' notes, each once, with the runs it applies to: `soac (2:0.2 seeds 0, 1, 2; 5:0.5 seed 0)`."""
    runs: dict[str, dict[str, dict[str, list[int]]]] = {}
    for e in entries:
        if e.get("note"):
            c = e["config"]
            runs.setdefault(e["note"], {}).setdefault(c["method"], {}).setdefault(c["level"], []).append(c["seed"])
    out = []
    for note, methods in runs.items():
        which = ", ".join(f"{m} (" + "; ".join(f"{lv} {'seed' if len(s) == 1 else 'seeds'} {', '.join(map(str, s))}"
                                               for lv, s in levels.items()) + ")" for m, levels in methods.items())
        out.append(f"- {which}: {note}")
    return out


def accuracy_command(entries: list[dict[str, Any]]) -> str:
    c0 = entries[0]["config"]
    methods = sorted({e["config"]["method"] for e in entries}, key=lambda m: (METHOD_ORDER.get(m, 9), m))
    seeds = sorted({e["config"]["seed"] for e in entries})
    levels = sorted({e["config"]["level"] for e in entries}, key=level_key)
    extra = [f"--preset {c0['preset']}"] + ([f"--init {c0['init']}"] if c0["init"] != "original" else [])
    extra += [f"--budget {c0['budget']}"] if c0["budget"] != "default" else []
    extra += [f"--set {o}" for o in c0["overrides"]] if c0["budget"] == "default" else []
    return (f"{PY}accuracy.py --methods {' '.join(methods)} --seeds {' '.join(map(str, seeds))} "
            f"--levels {' '.join(levels)} {' '.join(extra)}")


def accuracy_section(results: Path) -> list[str]:
    entries = load("accuracy", results)
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for e in entries:  # a budget's overrides differ per method: a table per budget, or per --set of `default`
        c = e["config"]
        overrides = c["overrides"] if c["budget"] == "default" else None
        groups[json.dumps([c["preset"], c["init"], c["budget"], overrides, c.get("device")])].append(e)
    out = []
    for key in sorted(groups, key=lambda k: (json.loads(k)[1] != "original", json.loads(k)[0] != "default", k)):
        group = groups[key]
        preset, init, budget, overrides, device = json.loads(key)
        title = f"`{preset}` preset, from `{init}`"
        title += f", budget `{budget}`" if budget != "default" else ""
        title += "".join(f" `--set {o}`" for o in overrides or [])
        title += f", device {device}" if device else ""
        out += [f"### {title}", "", "```", accuracy_command(group), "```", provenance(group), ""]
        out += table(["method", "start error", "seeds", "extrinsic rotation deg, median over cameras",
                      "worst camera deg", "extrinsic translation cm, median", "worst camera cm",
                      "ATE cm, whole drive", "rig spread deg", "wall s"], accuracy_rows(group))
        out += ["", "<details><summary>Per seed</summary>", ""]
        out += table(["method", "level", "seed", "ext. rot deg median (max)", "ext. trans cm median (max)",
                      "ATE cm", "every camera better", "wall s", "date"], per_seed_rows(group))
        out += ["", "</details>", ""]
        out += run_notes(group)
        out += [""] if out[-1] else []
    return out or ["No accuracy results yet: run `benchmarks/accuracy.py`.", ""]


# --- selection ----------------------------------------------------------------------------------------------------
def sensitivity_table(numbers: dict[str, Any], series: str) -> list[str]:
    levels = numbers["levels"]
    rows = []
    for unit, per_series in numbers["units"].items():
        for metric, m in (per_series.get(series) or {}).items():
            values = m.get("values") or [None] * len(levels)
            rows.append([unit, metric, *("—" if v is None else f"{v:.4g}" for v in values),
                         {True: "yes", False: "no", None: "—"}[m.get("ground_truth_best")],
                         {True: "yes", False: "no", None: "—"}[m.get("monotonic")], signed(m.get("spearman"))])
    return table(["unit", "metric", *(f"{lv:g}x" for lv in levels), "ground truth best", "monotonic",
                  "Spearman with true error"], rows)


def sensitivity_block(e: dict[str, Any]) -> list[str]:
    c, n = e["config"], e["numbers"]
    command = (f"{PY}selection.py --questions sensitivity --preset {c['preset']} --draws {c['draws']} "
               f"--series {' '.join(c['series'])} --metrics {','.join(c['metrics'])}"
               + "".join(f" --set {o}" for o in c["metric_overrides"]))
    out = [f"### Sensitivity: {', '.join(c['metrics'])} on `{c['preset']}`, {plural(c['draws'], 'draw')} per level", "",
           "```", command, "```", provenance([e]), ""]
    for series in c["series"]:
        angle, distance = n["series_at_level_1"][series]
        what = "every camera extrinsic" if series == "extrinsic" else "every rig pose, independently"
        out += [f"`{series}` series: {what} off by level x ({angle:g}°, {100 * distance:g} cm).", ""]
        out += sensitivity_table(n, series) + [""]
    pooled = {m: r for m, r in (n.get("pooled_spearman") or {}).items() if r is not None}
    if pooled:
        out += ["Spearman with the true error, every pose set and unit pooled: "
                + ", ".join(f"{m} {r:+.2f}" for m, r in pooled.items()) + ".", ""]
    return out + ([f"Note: {e['note']}", ""] if e.get("note") else [])


def vote_block(e: dict[str, Any]) -> list[str]:
    c, n = e["config"], e["numbers"]
    command = f"{PY}selection.py --questions vote --preset {c['preset']} --metrics {','.join(c['metrics'])}" + "".join(
        f" --set {o}" for o in c["metric_overrides"])
    out = [f"### The vote on `{c['preset']}`: {', '.join(c['candidates'])}", "", "```", command, "```",
           provenance([e]), ""]
    metrics = list(n.get("mean_values") or {})
    rows = [[p, *(num((n["mean_values"][m] or {}).get(p), 3) for m in metrics), num(n["true_error_m"].get(p), 3)]
            for p in n["candidates"]]
    out += table(["pose set", *(f"{m} (mean)" for m in metrics), "true error m (mean)"], rows) + [""]
    out += table(["subsequence", "selected by the vote", "truly best", "decided by"],
                 [[s, v["winner"], v.get("truly_best") or "—", v.get("decided_by") or "—"]
                  for s, v in n["subsequences"].items()]) + [""]
    acc = n.get("vote_accuracy") or {}
    per_metric = ", ".join(f"{m} {a['hits']}/{a['total']}" for m, a in (n.get("metric_accuracy") or {}).items())
    out += [f"The vote selects the truly best pose set in {acc.get('hits')}/{acc.get('total')} subsequences; "
            f"each metric alone: {per_metric}."]
    spearman = {m: r for m, r in (n.get("spearman") or {}).items() if r is not None}
    if spearman:
        out += ["Spearman with the true error over the (pose set, subsequence) pairs: "
                + ", ".join(f"{m} {r:+.2f}" for m, r in spearman.items()) + "."]
    return out + [""] + ([f"Note: {e['note']}", ""] if e.get("note") else [])


def selection_section(results: Path) -> list[str]:
    entries = load("selection", results)
    out = []
    def order(e: dict[str, Any]) -> tuple:
        c = e["config"]
        return c["question"] != "sensitivity", c["preset"] != "default", e["date"], json.dumps(c)

    for e in sorted(entries, key=order):
        out += sensitivity_block(e) if e["config"]["question"] == "sensitivity" else vote_block(e)
    return out or ["No selection results yet: run `benchmarks/selection.py`.", ""]


# --- speed --------------------------------------------------------------------------------------------------------
def scaleout_block(entries: list[dict[str, Any]]) -> list[str]:
    out = ["### Bench scale-out", ""]
    for e in entries:
        c, n = e["config"], e["numbers"]
        out += ["```", f"{PY}speed.py scaleout --preset {c['preset']} --runs {' '.join(c['runs'])}", "```",
                provenance([e]), ""]
        first = c["runs"][0]
        out += table(["run", "wall s", f"speed-up over {first}", "metric jobs", "largest relative difference"],
                     [[run, num(r["wall_s"], 1), f"x{n['runs'][first]['wall_s'] / r['wall_s']:.2f}",
                       str(r.get("metric_jobs", "—")), f"{r['max_relative_difference']:.1e}"
                       if r.get("max_relative_difference") is not None else "—"] for run, r in n["runs"].items()])
        out += [""] + notes([e], lambda e: f"`{e['config']['preset']}`") + ([""] if e.get("note") else [])
    return out


def stages_block(entries: list[dict[str, Any]]) -> list[str]:
    entries = sorted(entries, key=lambda e: (e["config"]["preset"], METHOD_ORDER.get(e["config"]["method"], 9),
                                             str(e["config"]["threads"])))
    preset = entries[0]["config"]["preset"]
    methods = sorted({e["config"]["method"] for e in entries}, key=lambda m: (METHOD_ORDER.get(m, 9), m))
    threads = sorted({str(e["config"]["threads"]) for e in entries})
    out = [f"### Optimizer wall time per stage, `{preset}` preset", "", "```",
           f"{PY}speed.py stages --preset {preset} --methods {' '.join(methods)} --threads {' '.join(threads)}",
           "```", provenance(entries), ""]
    rows = [[e["config"]["method"], e["config"]["preset"], str(e["config"]["threads"]), num(e["numbers"]["wall_s"], 0),
             ", ".join(f"{k} {v:.0f}" for k, v in e["numbers"]["stage_wall_s"].items() if v is not None) or "—",
             num(e["numbers"].get("peak_memory_mb") or e["numbers"].get("peak_rss_mb"), 0)] for e in entries]
    out += table(["method", "preset", "threads", "wall s", "stages (s)", "peak memory MB"], rows)
    return out + [""] + notes(entries, lambda e: e["config"]["method"]) + ([""] if any(e.get("note") for e in entries)
                                                                          else [])


def objective_block(entries: list[dict[str, Any]]) -> list[str]:
    repeats = entries[0]["config"]["repeats"]
    out = ["### The photometric objective per evaluation, `default` preset", "", "```",
           f"{PY}speed.py objective --repeats {repeats}", "```", provenance(entries), ""]
    rows = [[e["config"]["stage"], e["config"]["scene"], num(e["numbers"]["s_per_evaluation"], 3),
             f"x{e['numbers']['ratio_to_global_shutter']:.2f}", str(e["numbers"]["observations"])] for e in entries]
    out += table(["stage", "scene", "CPU s per evaluation", "against global shutter", "observations"], rows)
    return out + [""] + notes(entries, lambda e: f"{e['config']['stage']}, {e['config']['scene']}") + (
        [""] if any(e.get("note") for e in entries) else [])


def speed_section(results: Path) -> list[str]:
    entries = load("speed", results)
    scale = [e for e in entries if e["config"]["question"] == "scaleout"]
    stage = [e for e in entries if e["config"]["question"] == "stages"]
    objective = [e for e in entries if e["config"]["question"] == "objective"]
    out = scaleout_block(scale) if scale else []
    out += objective_block(objective) if objective else []
    for preset in sorted({e["config"]["preset"] for e in stage}, key=lambda p: p != "default"):
        out += stages_block([e for e in stage if e["config"]["preset"] == preset])
    return out or ["No speed results yet: run `benchmarks/speed.py`.", ""]


# --- demo ---------------------------------------------------------------------------------------------------------
def demo_section(results: Path) -> list[str]:
    entries = sorted(load("demo_timing", results), key=lambda e: e["config"]["budget"] != "quick")
    if not entries:
        return ["No demo timings yet: run `benchmarks/demo_timing.py`.", ""]
    budgets = " ".join(dict.fromkeys(e["config"]["budget"] for e in entries))
    out = ["```", f"{PY}demo_timing.py --budgets {budgets}", "```", provenance(entries), ""]
    rows = []
    for e in entries:
        n, t = e["numbers"], e["numbers"].get("timings_s") or {}
        acc = n.get("vote_accuracy") or {}
        truth = ", ".join(f"{p} {x:.3f}" for p, x in (n.get("true_error_m") or {}).items() if x is not None)
        minutes, seconds = divmod(round(n["wall_s"]), 60)
        rows.append([f"`drivepose demo{' --quick' if e['config']['budget'] == 'quick' else ''}`",
                     f"{minutes} min {seconds:02d} s", num(n.get("cpu_s"), 0),
                     f"{num(t.get('convert_s'), 0)} / {num(t.get('optimize_s'), 0)} / {num(t.get('bench_s'), 0)}",
                     truth, f"{acc.get('hits')}/{acc.get('total')}", e["date"][:10]])
    out += table(["command", "wall", "CPU s", "scene / optimizers / bench s", "true error m (mean)",
                  "vote truly best", "date"], rows)
    return out + [""] + notes(entries, lambda e: e["config"]["budget"]) + ([""] if any(e.get("note") for e in entries)
                                                                          else [])


# --- rehearsal ----------------------------------------------------------------------------------------------------
def timing_label(c: dict[str, Any]) -> str:
    """A configuration's time effects, `key=value` in lower case, comma-separated ("" without any)."""
    return ", ".join(f"{k}={v}".lower() for k, v in (c.get("timing") or {}).items())


def scene_label(c: dict[str, Any]) -> str:
    """A rehearsal scene by its preset, its drive where it is not the preset's default (the whole drive for kitti360,
    the first subsequence for the others) and its time effects."""
    label = c["preset"]
    if "drive" in c:
        label += " (whole drive)" if c["drive"] == "full" else " (first subsequence)"
    if c.get("timing"):
        label += ", " + timing_label(c)
    return label


def method_label(c: dict[str, Any]) -> str:
    return c["method"] + "".join(f" `{o}`" for o in c.get("overrides") or [])


def rehearsal_section(results: Path) -> list[str]:
    from rehearsal import HEADER, method_row, paper_table

    entries = load("rehearsal", results)
    if not entries:
        return ["No rehearsal results yet: run `benchmarks/rehearsal.py`.", ""]
    by_step = {step: [e for e in entries if e["config"]["step"] == step] for step in ("convert", "optimize", "bench")}
    out = [provenance(entries), ""]
    rows = []
    for e in by_step["convert"]:
        c, n = e["config"], e["numbers"]
        cost = (f"derived from {n['derived_from']}" if "derived_from" in n
                else f"{n['wall_s'] / 60:.1f} min, {n['peak_rss_mb'] / 1024:.1f} GB")
        if e.get("note"):
            cost += f" ({e['note']})"
        rows.append([c["preset"], c["level"], str(c["seed"]), ", ".join(filter(None, [c.get("drive", "full"),
                                                                                   timing_label(c)])),
                     f"{n['images']} ({n['megapixels']:.0f} Mpx)", ", ".join(n["subsequences"]), cost,
                     f"{n['disk_mb'] / 1024:.1f} GB"])
    out += table(["preset", "level", "seed", "drive, time effects", "images", "subsequences", "convert", "disk"],
                 rows) + [""]
    out += [HEADER, *(method_row(scene_label(e["config"]), e["config"]["level"], e["config"]["seed"],
                                 method_label(e["config"]), e["numbers"]) for e in by_step["optimize"]), ""]
    run_notes = notes(by_step["optimize"], lambda e: " ".join(
        [scene_label(e["config"]), e["config"]["level"], f"seed {e['config']['seed']}", method_label(e["config"])]))
    out += [*run_notes, ""] if run_notes else []
    for e in by_step["bench"]:
        c, n = e["config"], e["numbers"]
        if n.get("status") == "failed":
            out += [f"**{scene_label(c)} {c['level']} seed {c['seed']}**: bench failed: {n['failure']}", ""]
            continue
        picked = "picked" if n["vote_picked_truly_best"] else "missed"
        out += [f"**{scene_label(c)} {c['level']} seed {c['seed']}**, subsequences {c['subsequences']} (bench "
                f"{n['wall_s'] / 60:.0f} min; the vote {picked} the truly best pose set):", "", paper_table(n), ""]
    return out


# --- time ---------------------------------------------------------------------------------------------------------
def time_section(results: Path) -> list[str]:
    from time_offsets import HEADER, row

    everything = load("time_offsets", results)
    entries = [e for e in everything if e["config"].get("step") != "drive"]
    if not entries:
        return ["No time results yet: run `benchmarks/time_offsets.py`.", ""]
    out = [provenance(entries), "", HEADER, *(row(e["config"], e["numbers"]) for e in entries), ""]
    run_notes = notes(entries, lambda e: f"{e['config']['case']} seed {e['config']['seed']}")
    out += [*run_notes, ""] if run_notes else []
    drives = sorted((e for e in everything if e["config"].get("step") == "drive"), key=lambda e: e["config"]["seed"])
    if drives:
        rows = [[str(e["config"]["seed"]), sid, f"{m['speed_mean_mps']:.2f} ± {m['speed_std_mps']:.2f}",
                 f"{m['speed_min_mps']:.2f}-{m['speed_max_mps']:.2f}", f"{m['accel_rms_mps2']:.2f}",
                 f"{m['yaw_rate_rms_dps']:.1f}"]
                for e in drives for sid, m in e["numbers"].items() if isinstance(m, dict)]
        out += ["The drives of the `offsets` scenes (ground truth, LiDAR frames): a time offset differs from an "
                "along-track translation only where the speed changes or the rig turns.", "",
                *table(["seed", "subsequence", "speed m/s", "range m/s", "acceleration rms m/s²", "yaw rate rms °/s"],
                       rows), ""]
    return out


def time_bias_section(results: Path) -> list[str]:
    from time_bias import BLUR_PX

    entries = load("time_bias", results)
    if not entries:
        return ["No time-bias results yet: run `benchmarks/time_bias.py`.", ""]
    blur = " / ".join(f"{b:g}" for b in BLUR_PX)
    rows = []
    for e in sorted(entries, key=lambda e: e["config"]["seed"]):
        n = e["numbers"]
        moved = [k.split("_blur")[0] for k in n if k.endswith(f"_blur{BLUR_PX[-1]:g}_minimum_ms")]
        for m in moved:
            rows.append([str(e["config"]["seed"]), "every camera" if m == "all" else m,
                         " / ".join(num(n.get(f"{m}_blur{b:g}_minimum_ms"), 2) for b in BLUR_PX),
                         f"{n[f'{m}_blur{BLUR_PX[-1]:g}_curvature']:.2e}"])
    return [provenance(entries), "", *table(["seed", "dt moved", f"minimum ms (blur {blur} px)",
                                             f"curvature at {BLUR_PX[-1]:g} px (loss / ms²)"], rows), ""]


# --- photometric bias ---------------------------------------------------------------------------------------------
def photometric_bias_section(results: Path) -> list[str]:
    from photometric_bias import BLUR_PX, EFFECTS, VARIANTS

    entries = load("photometric_bias", results)
    if not entries:
        return ["No photometric-bias results yet: run `benchmarks/photometric_bias.py`.", ""]
    names = {json.dumps(v, sort_keys=True): k for k, v in VARIANTS.items()}

    def variant(e: dict) -> str:
        return names.get(json.dumps(e["config"]["variant"], sort_keys=True), str(e["config"]["variant"]))

    def effects(e: dict) -> str:
        on = [k for k in EFFECTS if e["config"]["scene"].get(f"realism.{k}")]
        return "all" if len(on) == len(EFFECTS) else "+".join(on) or "none"

    axes = [ax for ax in ("x", "y", "z") if any(ax in e["config"]["axes"] for e in entries)]
    rows = []
    for e in sorted(entries, key=lambda e: (effects(e) != "none", effects(e), list(VARIANTS).index(variant(e))
                                            if variant(e) in VARIANTS else 99, e["config"]["seed"])):
        n = e["numbers"]
        cells = [" / ".join(num(n.get(f"{ax}_blur{b:g}_minimum_cm"), 1) for b in BLUR_PX)
                 if ax in e["config"]["axes"] else "" for ax in axes]
        rows.append([effects(e), variant(e), str(e["config"]["seed"]), f"{n['points']} / {n['observations']}", *cells])
    blur = " / ".join(f"{b:g}" for b in BLUR_PX)
    return [provenance(entries), "",
            *table(["sensor effects", "variant", "seed", "points / observations",
                    *(f"{ax} minimum cm (blur {blur} px)" for ax in axes)], rows), ""]


# --- nuScenes frames and fisheyes ---------------------------------------------------------------------------------
def nuscenes_frames_section(results: Path) -> list[str]:
    from rehearsal import HEADER, method_row

    entries = load("nuscenes_frames", results)
    optimize = [e for e in entries if e["config"].get("step") == "optimize"]
    if not optimize:
        return ["No nuScenes frame results yet: run `benchmarks/nuscenes_frames.py`.", ""]
    header = HEADER.replace("| method |", "| frames |").split("\n")
    rows = [method_row("nuscenes", e["config"]["level"], e["config"]["seed"], e["config"]["frames"], e["numbers"])
            + (f" {e['numbers']['images']} / {e['numbers']['sweeps']} |" if "images" in e["numbers"] else " |")
            for e in optimize]
    out = [provenance(optimize), "", header[0] + " images / sweeps in 000 |", header[1] + "---|", *rows, ""]
    run_notes = notes(optimize, lambda e: f"{e['config']['frames']} seed {e['config']['seed']}")
    return out + ([*run_notes, ""] if run_notes else [])


def fisheye_section(results: Path) -> list[str]:
    entries = load("fisheye", results)
    if not entries:
        return ["No fisheye results yet: run `benchmarks/fisheye.py`.", ""]
    rows = []
    for e in entries:
        c, n = e["config"], e["numbers"]
        if n.get("status") == "failed":
            rows.append([str(c["seed"]), f"{c['scene']['image_scale']:g}", f"failed: {n['failure']}", "", "", "", ""])
            continue
        cams = ", ".join(f"{k} {v['rotation_deg']:.3f}° / {v['translation_cm']:.2f} cm"
                         for k, v in sorted(n["per_camera"].items()))
        k = n["by_kind"]
        rows.append([str(c["seed"]), f"{c['scene']['image_scale']:g}", cams,
                     f"{k['perspective']['rotation_deg']:.3f}° / {k['perspective']['translation_cm']:.2f} cm",
                     f"{k['fisheye']['rotation_deg']:.3f}° / {k['fisheye']['translation_cm']:.2f} cm",
                     f"{n['ate_subsequences_cm']['before']:.2f} → {n['ate_subsequences_cm']['after']:.2f}",
                     f"{n['wall_s'] / 60:.0f} min, {(n['peak_rss_mb'] or 0) / 1024:.1f} GB"])
    out = [provenance(entries), "",
           *table(["seed", "image scale", "after: each camera (rotation / translation)", "perspective median",
                   "fisheye median", "ATE cm", "optimize"], rows), ""]
    run_notes = notes(entries, lambda e: f"seed {e['config']['seed']}")
    return out + ([*run_notes, ""] if run_notes else [])


# --- selection over mixtures -------------------------------------------------------------------------------------
def mixtures_command(c: dict[str, Any], results_name: str) -> str:
    """The `mixtures.py` command line of a summary's config (options at their defaults left out)."""
    from mixtures import parse_args

    default = vars(parse_args([]))
    parts = [f"{PY}mixtures.py --presets {' '.join(c['presets'])} --seeds {' '.join(map(str, c['seeds']))}"]
    parts += [f"--{k} {c[k]}" for k in ("mixtures", "candidates", "pool") if c.get(k, default[k]) != default[k]]
    if c.get("time_probability"):
        parts.append(f"--time-probability {c['time_probability']:g}")
    if c["metrics"] != default["metrics"]:
        parts.append(f"--metrics {c['metrics']}")
    parts += [f"--set {o}" for o in c.get("metric_overrides", [])]
    if results_name != "mixtures":
        parts.append(f"--out benchmarks/results/{results_name}.json")
    return " ".join(parts)


def mixtures_section(results: Path, results_name: str = "mixtures") -> list[str]:
    entries = load(results_name, results)
    summaries = [e for e in entries if e["config"].get("summary")]
    if not summaries:
        return [f"No results yet: run `benchmarks/mixtures.py --out benchmarks/results/{results_name}.json`.", ""]
    out = []
    for e in summaries:
        c, n = e["config"], e["numbers"]
        benches = [b for b in entries if not b["config"].get("summary") and b["config"]["preset"] in c["presets"]
                   and b["config"]["seed"] in c["seeds"] and b["config"]["metrics"] == c["metrics"]
                   and b["config"].get("time_probability") == c.get("time_probability")
                   and b["config"].get("metric_overrides", []) == c.get("metric_overrides", [])]
        out += [f"### {n['all']['benches']} benches on {', '.join(c['presets'])}, seeds "
                f"{', '.join(map(str, c['seeds']))}: {n['all']['rows']} (bench, subsequence) choices", "",
                "```", mixtures_command(c, results_name), "```",
                provenance(benches + [e]), "", f"Metrics: {c['metrics']}."
                + (f" Time offsets: a drawn candidate's cameras get them with probability {c['time_probability']:g}."
                   if c.get("time_probability") else ""), ""]
        parts = [("all", n["all"]), *n["presets"].items()]
        rows = []
        for name, part in parts:
            for rule, r in part["rules"].items():
                by = r["accuracy_by_definition"]
                rows.append([name, str(part["rows"]), rule, num(r["accuracy"]), num(r["regret_mean"], 3),
                             num(r["regret_max"]), f"{num(r['close_accuracy'])} ({r['close_rows']})",
                             num(r["too_close_rate"]), num(r["clear_accuracy"]),
                             " / ".join(num(by[d]) for d in ("pixel", "lidar", "true_error"))])
        gap = n["all"]["close_gap"]
        out += table(["scenes", "choices", "rule", "accuracy", "mean regret", "worst regret",
                      f"accuracy where the two best differ < {gap * 100:.0f} % (choices)",
                      "too close to call", "accuracy of the clear calls",
                      "accuracy, truly best by pixel / lidar / true_error"], rows) + [""]
        rows = []
        for name, part in parts:
            for m, r in part["metrics"].items():
                rho, within = r["spearman_pooled"], r["spearman_within_mean"]
                rows.append([name, m, num(r["best_is_truly_best"]),
                             *(f"{signed(rho.get(t))} ({signed(within.get(t))})"
                               for t in ("true_pixel_px", "true_lidar_m", "true_error"))])
        out += table(["scenes", "metric", "its best = truly best", "ρ with true_pixel_px (within)",
                      "ρ with true_lidar_m (within)", "ρ with true_error (within)"], rows) + [""]
        out += ["Accuracy: the rule chose a truly best candidate (lowest pixel error; the LiDAR error decides within "
                "1 %). Regret: pixel error of the chosen over that of the truly best. ρ: Spearman, pooled over every "
                "(bench, subsequence, candidate), and in brackets the mean of the per-subsequence ρ.", ""]
    return out


def scaling_section(results: Path) -> list[str]:
    import scaling

    everything = load("scaling", results)
    entries = [e for e in everything if e["numbers"].get("status") != "failed"]
    if not entries:
        return ["No scaling results yet: run `benchmarks/scaling.py`.", ""]
    axes = [a for a in ("frames", "image", "cameras") if any(e["config"]["axis"] == a for e in entries)]
    out = [provenance(entries), "", scaling.report(entries, axes), ""]
    failed = [f"{e['config']['axis']} {e['config']['size']:g}" for e in everything
              if e["numbers"].get("status") == "failed"]
    if failed:
        out += [f"Failed points: {', '.join(failed)}.", ""]
    return out + ["![scaling](results/scaling.png)", ""]


SECTIONS: dict[str, Callable[[Path], list[str]]] = {"accuracy": accuracy_section, "selection": selection_section,
                                                     "speed": speed_section, "demo_timing": demo_section,
                                                     "rehearsal": rehearsal_section,
                                                     "photometric_bias": photometric_bias_section,
                                                     "mixtures": mixtures_section,
                                                     "mixtures_nvs": lambda r: mixtures_section(r, "mixtures_nvs"),
                                                     "time_offsets": time_section,
                                                     "nuscenes_frames": nuscenes_frames_section,
                                                     "fisheye": fisheye_section, "time_bias": time_bias_section,
                                                     "scaling": scaling_section}


def render(text: str, results: Path) -> str:
    for name, build in SECTIONS.items():
        begin, end = f"<!-- generated: {name} -->", f"<!-- end generated: {name} -->"
        body = "\n".join([begin, "", *build(results), end])
        pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
        if pattern.search(text):
            text = pattern.sub(lambda _: body, text)
        else:
            text = text.rstrip("\n") + "\n\n" + body + "\n"
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--readme", type=Path, default=README)
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--check", action="store_true", help="only check that the README is up to date")
    args = ap.parse_args(argv)
    old = args.readme.read_text() if args.readme.is_file() else "# Benchmarks\n"
    new = render(old, args.results)
    if args.check:
        if new != old:
            print(f"{args.readme} is not up to date: run {PY}make_readme.py", file=sys.stderr)
            return 1
        return 0
    if new != old:
        from drivepose.atomic import write_text

        write_text(args.readme, new)
        print(f"wrote {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
