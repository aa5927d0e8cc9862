"""Leaderboard tables: ranks (best bold, second underlined), means, improved-over-`original` counts, renderers.

Pure functions over a `ScoreTable` (one dataset: rows = (scene, subsequence), columns = pose sets, one value per
metric), so they are tested on hand-made tables:

```python
table = ScoreTable("synthetic", {"reprojection": MetricInfo("reprojection", "px", False)}, ["original", "moisst"],
                   [("demo", "000")], {("demo", "000", "original", "reprojection"): 0.9, ...})
dense_ranks({"original": 0.9, "moisst": 0.8}, higher_is_better=False)   # {"moisst": 1, "original": 2}
improved_counts(table)["reprojection"]["moisst"]                          # {"improved": 1, "compared": 1, ...}
```
Ranking: per row and metric, among the ranked columns (the reference, e.g. `ground_truth`, is never ranked) that
have a value; equal values (relative 1e-9) share a rank; ranks are dense (1, 1, 2): rank 1 is bold, rank 2 is
underlined. Mean row: per metric, the mean over the rows where every ranked column has a value ("common rows"), so
columns are compared on the same subsequences; `rows_used` says how many.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

from .spec import BASELINE

DEFAULT_FAMILIES = {"reprojection": "triangulation", "track-length": "triangulation", "p2m": "geometry",
                    "prec": "geometry", "psnr": "nvs", "ssim": "nvs", "lpips": "nvs"}
FAMILY_ORDER = ("triangulation", "geometry", "nvs")
FAMILY_TITLES = {"triangulation": "Triangulation (COLMAP, fixed poses)",
                 "geometry": "Geometric consistency (LiDAR to image mesh)", "nvs": "Novel view synthesis",
                 "true": "True error (ground truth)"}
REL_TOL = 1e-9


@dataclass(frozen=True)
class MetricInfo:
    name: str
    unit: str = ""
    higher_is_better: bool = False
    family: str = "other"
    kind: str = "proxy"  # 'proxy' (ground-truth-free metric, votes) | 'true' (error against ground truth)
    description: str = ""

    @property
    def arrow(self) -> str:
        return "↑" if self.higher_is_better else "↓"

    @property
    def label(self) -> str:
        return f"{self.name} {self.arrow}" + (f" [{self.unit}]" if self.unit else "")

    def to_dict(self) -> dict[str, Any]:
        return {"unit": self.unit, "higher_is_better": self.higher_is_better, "family": self.family,
                "kind": self.kind, "description": self.description}


def family_of(name: str, cls: Any = None) -> str:
    """A metric's family: the plugin class's `family` attribute, else drivepose's built-in grouping, else 'other'."""
    fam = getattr(cls, "family", None) if cls is not None else None
    return str(fam) if fam else DEFAULT_FAMILIES.get(name, "other")


RowKey = tuple[str, str]  # (scene, subsequence)


@dataclass
class ScoreTable:
    """One dataset's scores: `values[(scene, subsequence, pose_set, metric)]` (None = could not run)."""

    dataset: str
    metrics: dict[str, MetricInfo]
    columns: list[str]  # pose sets shown, in order
    rows: list[RowKey]
    values: dict[tuple[str, str, str, str], float | None]
    reasons: dict[tuple[str, str, str, str], str] = field(default_factory=dict)
    reference: str | None = None  # shown (if in columns) but never ranked

    @property
    def ranked(self) -> list[str]:
        return [c for c in self.columns if c != self.reference]

    def value(self, row: RowKey, pose_set: str, metric: str) -> float | None:
        v = self.values.get((row[0], row[1], pose_set, metric))
        return None if v is None or not math.isfinite(v) else float(v)

    def row_values(self, row: RowKey, metric: str, columns: Iterable[str] | None = None) -> dict[str, float | None]:
        return {c: self.value(row, c, metric) for c in (self.ranked if columns is None else columns)}


# --- ranks --------------------------------------------------------------------------------------------------
def _same(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=REL_TOL, abs_tol=1e-12)


def _sorted_groups(values: dict[str, float | None], higher_is_better: bool) -> list[list[str]]:
    """Names with a value, grouped by equal value, best group first."""
    present = sorted(((v, k) for k, v in values.items() if v is not None and math.isfinite(v)),
                     key=lambda x: -x[0] if higher_is_better else x[0])
    groups: list[list[str]] = []
    last: float | None = None
    for v, k in present:
        if last is not None and _same(v, last):
            groups[-1].append(k)
        else:
            groups.append([k])
            last = v
    return groups


def dense_ranks(values: dict[str, float | None], higher_is_better: bool) -> dict[str, int | None]:
    """1 = best; equal values share a rank; the next distinct value gets the next integer; None without a value."""
    ranks: dict[str, int | None] = {k: None for k in values}
    for i, group in enumerate(_sorted_groups(values, higher_is_better)):
        for k in group:
            ranks[k] = i + 1
    return ranks


def average_ranks(values: dict[str, float | None], higher_is_better: bool) -> dict[str, float | None]:
    """Competition ranks 1..n with ties at their average (scipy's rankdata 'average'); None without a value."""
    ranks: dict[str, float | None] = {k: None for k in values}
    position = 1
    for group in _sorted_groups(values, higher_is_better):
        avg = position + (len(group) - 1) / 2.0
        for k in group:
            ranks[k] = avg
        position += len(group)
    return ranks


def is_better(a: float, b: float, higher_is_better: bool) -> bool:
    return not _same(a, b) and (a > b if higher_is_better else a < b)


# --- aggregates ---------------------------------------------------------------------------------------------
def mean_row(table: ScoreTable) -> dict[str, Any]:
    """Per metric: column means over the common rows (every ranked column has a value) and their dense ranks."""
    values: dict[str, dict[str, float | None]] = {}
    ranks: dict[str, dict[str, int | None]] = {}
    used: dict[str, int] = {}
    for m, info in table.metrics.items():
        common = [r for r in table.rows if all(table.value(r, c, m) is not None for c in table.ranked)]
        used[m] = len(common)
        values[m] = {}
        for c in table.columns:
            vs = [table.value(r, c, m) for r in common]
            vs = [v for v in vs if v is not None]
            values[m][c] = float(sum(vs) / len(vs)) if vs else None
        ranks[m] = dense_ranks({c: values[m][c] for c in table.ranked}, info.higher_is_better)
    return {"values": values, "ranks": ranks, "rows_used": used, "rows": len(table.rows)}


def improved_counts(table: ScoreTable, baseline: str = BASELINE) -> dict[str, dict[str, dict[str, int]]]:
    """Per metric and pose set (other than `baseline`): rows where it is better / worse / equal than `baseline`,
    out of the rows where both have a value (`compared`); `rows` is the number of rows of the table."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for m, info in table.metrics.items():
        out[m] = {}
        for c in table.columns:
            if c == baseline:
                continue
            counts = {"improved": 0, "regressed": 0, "equal": 0, "compared": 0, "rows": len(table.rows)}
            for r in table.rows:
                a, b = table.value(r, c, m), table.value(r, baseline, m)
                if a is None or b is None:
                    continue
                counts["compared"] += 1
                if _same(a, b):
                    counts["equal"] += 1
                elif is_better(a, b, info.higher_is_better):
                    counts["improved"] += 1
                else:
                    counts["regressed"] += 1
            out[m][c] = counts
    return out


def relative_change(value: float | None, baseline: float | None, higher_is_better: bool) -> float | None:
    """Signed change vs the baseline in percent, positive = improvement; None when either is missing or 0."""
    if value is None or baseline is None or baseline == 0:
        return None
    change = (value - baseline) / abs(baseline) * 100.0
    return change if higher_is_better else -change


def family_tables(metrics: dict[str, MetricInfo]) -> list[dict[str, Any]]:
    """Metrics grouped into tables: the known families in order, then others, then the true errors."""
    groups: dict[str, list[str]] = {}
    for name, info in metrics.items():
        groups.setdefault("true" if info.kind == "true" else info.family, []).append(name)
    order = [f for f in FAMILY_ORDER if f in groups] + sorted(f for f in groups if f not in FAMILY_ORDER and
                                                              f != "true") + (["true"] if "true" in groups else [])
    return [{"family": f, "title": FAMILY_TITLES.get(f, f.capitalize()), "metrics": groups[f]} for f in order]


def table_document(table: ScoreTable, baseline: str = BASELINE) -> dict[str, Any]:
    """The JSON-ready leaderboard of one dataset (rows with values, reasons and ranks; mean; improved counts)."""
    rows = []
    for r in table.rows:
        values = {m: {c: table.value(r, c, m) for c in table.columns} for m in table.metrics}
        reasons = {m: {c: table.reasons[(r[0], r[1], c, m)] for c in table.columns
                       if (r[0], r[1], c, m) in table.reasons and values[m][c] is None} for m in table.metrics}
        ranks = {m: dense_ranks({c: values[m][c] for c in table.ranked}, info.higher_is_better)
                 for m, info in table.metrics.items()}
        rows.append({"scene": r[0], "subsequence": r[1], "label": f"{r[0]}/{r[1]}", "values": values,
                     "reasons": {m: v for m, v in reasons.items() if v}, "ranks": ranks})
    return {"name": table.dataset, "columns": list(table.columns), "ranked": table.ranked,
            "reference": table.reference if table.reference in table.columns else None,
            "metrics": {m: info.to_dict() for m, info in table.metrics.items()},
            "tables": family_tables(table.metrics), "rows": rows, "mean": mean_row(table),
            "improved": improved_counts(table, baseline) if baseline in table.columns else {}}


def summary_document(datasets: Sequence[dict[str, Any]], columns: Sequence[str], reference: str | None,
                     metrics: dict[str, MetricInfo]) -> dict[str, Any]:
    """Rows = datasets (their mean rows), columns = pose sets, ranked again."""
    ranked = [c for c in columns if c != reference]
    rows = []
    for d in datasets:
        values = {m: {c: d["mean"]["values"].get(m, {}).get(c) for c in columns} for m in metrics}
        ranks = {m: dense_ranks({c: values[m][c] for c in ranked}, info.higher_is_better)
                 for m, info in metrics.items()}
        rows.append({"dataset": d["name"], "label": d["name"], "values": values, "ranks": ranks,
                     "rows_used": d["mean"]["rows_used"]})
    return {"columns": list(columns), "ranked": ranked, "tables": family_tables(metrics), "rows": rows}


# --- rendering ------------------------------------------------------------------------------------------------
def format_value(value: float | None) -> str:
    if value is None:
        return "n/a"
    if value == 0 or 1e-3 <= abs(value) < 1e5:
        return f"{value:.4g}"
    return f"{value:.3e}"


def _cells(row: dict[str, Any], metric: str, columns: Sequence[str]) -> list[tuple[str, int | None]]:
    return [(format_value(row["values"].get(metric, {}).get(c)), row["ranks"].get(metric, {}).get(c)) for c in columns]


def _md_cell(text: str, rank: int | None) -> str:
    if rank == 1:
        return f"**{text}**"
    if rank == 2:
        return f"<u>{text}</u>"
    return text


def _md_table(title: str, label: str, rows: Sequence[dict[str, Any]], metrics: Sequence[str],
              infos: dict[str, dict[str, Any]], columns: Sequence[str], extra_rows: Sequence[dict] = ()) -> str:
    header = [label] + [f"{m} {'↑' if infos[m]['higher_is_better'] else '↓'}"
                        f"{' [' + infos[m]['unit'] + ']' if infos[m]['unit'] else ''}: {c}"
                        for m in metrics for c in columns]
    lines = [f"#### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in list(rows) + list(extra_rows):
        cells = [row["label"]]
        for m in metrics:
            cells += [_md_cell(t, r) for t, r in _cells(row, m, columns)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_markdown(doc: dict[str, Any]) -> str:
    """The leaderboard document as Markdown: per dataset one table per metric family, improved counts, vote."""
    out = [f"# Bench: {doc['name']}", "",
           f"Pose sets: {', '.join(doc['pose_sets'])}. Best **bold**, second <u>underlined</u> (per row and metric, "
           f"among {', '.join(doc['ranked'])}); ↓ lower is better, ↑ higher is better. The `mean` row averages the "
           f"subsequences where every ranked pose set has a value.", ""]
    infos = doc["metrics"]
    if len(doc["datasets"]) > 1:
        out += ["## All datasets", ""]
        s = doc["summary"]
        for t in s["tables"]:
            out.append(_md_table(t["title"], "dataset", s["rows"], t["metrics"], infos, s["columns"]))
    for d in doc["datasets"]:
        out += [f"## {d['name']}", ""]
        mean = {"label": "mean", "values": d["mean"]["values"], "ranks": d["mean"]["ranks"]}
        for t in d["tables"]:
            out.append(_md_table(t["title"], "scene/subsequence", d["rows"], t["metrics"], infos, d["columns"],
                                 [mean]))
        if d["improved"]:
            out += ["#### Subsequences improved over `original`", "",
                    "| metric | " + " | ".join(c for c in d["columns"] if c != doc["baseline"]) + " |",
                    "|---|" + "---|" * (len(d["columns"]) - 1)]
            for m, per in d["improved"].items():
                out.append(f"| {m} {'↑' if infos[m]['higher_is_better'] else '↓'} | " + " | ".join(
                    f"{per[c]['improved']}/{per[c]['compared']}" for c in d["columns"] if c in per) + " |")
            out.append("")
        gt = d.get("ground_truth")
        if gt:
            out += ["#### Ground truth", "", f"True error: {gt['definition']}", "",
                    "| metric | Spearman ρ with true error | expected sign | n | metric's best = truly best |",
                    "|---|---|---|---|---|"]
            for m, c in gt["correlation"].items():
                rho = "n/a" if c["rho"] is None else f"{c['rho']:+.2f}"
                acc = gt["metric_accuracy"].get(m, {})
                out.append(f"| {m} | {rho} | {c['expected_sign']} | {c['n']} | "
                           f"{acc.get('hits', 0)}/{acc.get('total', 0)} |")
            va = gt["vote_accuracy"]
            out += ["", f"The {_rule_title(d.get('vote'))} picked the truly best pose set in "
                        f"{va['hits']}/{va['total']} subsequences.", ""]
        if d.get("vote"):
            out.append(vote_markdown(d["vote"]))
    return "\n".join(out)


RULE_TITLES = {"majority": "majority vote", "borda": "rank sum (Borda)", "spread": "spread-normalised sum",
               "family": "vote of the metric families"}


def _rule_title(votes: Sequence[dict[str, Any]] | None) -> str:
    rule = votes[0].get("rule", "majority") if votes else "majority"
    return RULE_TITLES.get(rule, rule)


def _too_close(v: dict[str, Any]) -> str:
    return f"too close to call ({' / '.join([v['winner'], *v['too_close']])})" if v.get("too_close") else "clear"


def vote_markdown(votes: Sequence[dict[str, Any]]) -> str:
    title = _rule_title(votes)
    score = votes[0].get("score_name", "votes") if votes else "votes"
    lines = [f"#### Selection: {title}", "",
             f"| scene/subsequence | selected | decided by | {score} | metric winners | call | truly best |",
             "|---|---|---|---|---|---|---|"]
    for v in votes:
        scores = v.get("scores") or v["votes"]
        reverse = score not in ("rank sum", "spread sum")  # lower is better for the sums
        tally = ", ".join(f"{k} {n:g}" for k, n in sorted(scores.items(), key=lambda x: -x[1] if reverse else x[1]))
        winners = "; ".join(f"{m}: {'/'.join(w)}" for m, w in v["metric_winners"].items())
        lines.append(f"| {v['scene']}/{v['subsequence']} | **{v['winner']}** | {v['decided_by']} | {tally} | "
                     f"{winners or '-'} | {_too_close(v)} | {v.get('truly_best') or '-'} |")
    return "\n".join(lines) + "\n"


def to_csv(doc: dict[str, Any]) -> str:
    """Long format: one line per (dataset, scene, subsequence, pose set, metric), plus the mean rows."""
    import csv

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["dataset", "scene", "subsequence", "pose_set", "metric", "kind", "value", "unit", "higher_is_better",
                "rank", "reason"])
    for d in doc["datasets"]:
        rows = [(r["scene"], r["subsequence"], r) for r in d["rows"]]
        rows.append(("", "mean", {"values": d["mean"]["values"], "ranks": d["mean"]["ranks"], "reasons": {}}))
        for scene, sub, r in rows:
            for m in d["metrics"]:
                info = doc["metrics"][m]
                for c in d["columns"]:
                    v = r["values"].get(m, {}).get(c)
                    rank = r["ranks"].get(m, {}).get(c)
                    w.writerow([d["name"], scene, sub, c, m, info["kind"], "" if v is None else repr(float(v)),
                                info["unit"], info["higher_is_better"], "" if rank is None else rank,
                                r["reasons"].get(m, {}).get(c, "")])
    return buf.getvalue()


def print_rich(doc: dict[str, Any], console: Any) -> None:
    """The leaderboard in the terminal: rich tables (bold best, underlined second), counts, vote."""
    from rich.markup import escape
    from rich.table import Table

    infos = doc["metrics"]

    def table(title: str, label: str, rows: Sequence[dict], metrics: Sequence[str], columns: Sequence[str],
              extra: Sequence[dict] = ()) -> Table:
        t = Table(title=escape(title), show_lines=False)
        t.add_column(label)
        for m in metrics:
            i = infos[m]
            for c in columns:
                t.add_column(escape(f"{m} {'↑' if i['higher_is_better'] else '↓'}\n{c}"), justify="right")
        every = list(rows) + list(extra)
        for i, row in enumerate(every):
            cells = [escape(row["label"])]
            for m in metrics:
                for text, rank in _cells(row, m, columns):
                    style = "bold" if rank == 1 else "underline" if rank == 2 else ""
                    cells.append(f"[{style}]{escape(text)}[/{style}]" if style else escape(text))
            t.add_row(*cells, end_section=bool(extra) and i == len(rows) - 1)  # a line above the mean row
        return t

    def tables(prefix: str, label: str, rows: Sequence[dict], tbs: Sequence[dict], columns: Sequence[str],
               extra: Sequence[dict] = ()) -> None:
        for tb in tbs:
            # One table per family when it fits the terminal, else one per metric.
            wide = 30 + 11 * len(tb["metrics"]) * len(columns) > console.width
            groups = [[m] for m in tb["metrics"]] if wide and len(tb["metrics"]) > 1 else [tb["metrics"]]
            for metrics in groups:
                title = tb["title"] if len(groups) == 1 else f"{tb['title']}: {metrics[0]}"
                console.print(table(f"{prefix}{title}", label, rows, metrics, columns, extra))

    if len(doc["datasets"]) > 1:
        s = doc["summary"]
        tables("all datasets: ", "dataset", s["rows"], s["tables"], s["columns"])
    for d in doc["datasets"]:
        mean = {"label": "mean", "values": d["mean"]["values"], "ranks": d["mean"]["ranks"]}
        tables(f"{d['name']}: ", "scene/subsequence", d["rows"], d["tables"], d["columns"], [mean])
        if d["improved"]:
            others = [c for c in d["columns"] if c != doc["baseline"]]
            t = Table(title=escape(f"{d['name']}: subsequences improved over {doc['baseline']}"))
            t.add_column("metric")
            for c in others:
                t.add_column(escape(c), justify="right")
            for m, per in d["improved"].items():
                t.add_row(escape(f"{m} {'↑' if infos[m]['higher_is_better'] else '↓'}"),
                          *[escape(f"{per[c]['improved']}/{per[c]['compared']}") for c in others])
            console.print(t)
        gt = d.get("ground_truth")
        if gt:
            for m, c in gt["correlation"].items():
                rho = "n/a" if c["rho"] is None else f"{c['rho']:+.2f}"
                console.print(escape(f"{m}: Spearman rho with the true error {rho} (expected {c['expected_sign']}, "
                                     f"n={c['n']})"))
            va = gt["vote_accuracy"]
            console.print(escape(f"the {_rule_title(d.get('vote'))} picked the truly best pose set in "
                                 f"{va['hits']}/{va['total']} subsequences"))
        for v in d.get("vote", []):
            scores = v.get("scores") or v["votes"]
            call = f"; {_too_close(v)}" if v.get("too_close") else ""
            console.print(escape(f"{v['scene']}/{v['subsequence']}: selected {v['winner']} ({_rule_title([v])}, "
                                 f"{v['decided_by']}; {v.get('score_name', 'votes')} "
                                 + ", ".join(f"{k} {n:g}" for k, n in scores.items()) + f"{call})"))


__all__ = ["MetricInfo", "ScoreTable", "family_of", "dense_ranks", "average_ranks", "is_better", "mean_row",
           "improved_counts", "relative_change", "family_tables", "table_document", "summary_document",
           "to_markdown", "to_csv", "print_rich", "format_value", "vote_markdown"]
