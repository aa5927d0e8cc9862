"""Leaderboard and vote on hand-made metric tables: ranks, ties, missing values, lower/higher-is-better, counts."""
from __future__ import annotations

import csv
import io

import pytest

from drivepose.bench.leaderboard import (
    MetricInfo,
    ScoreTable,
    average_ranks,
    dense_ranks,
    family_tables,
    improved_counts,
    mean_row,
    relative_change,
    table_document,
    to_csv,
    to_markdown,
)
from drivepose.bench.vote import extrinsics_winner, majority_vote

REPRO = MetricInfo("reprojection", "px", False, "triangulation")
TRACK = MetricInfo("track-length", "obs", True, "triangulation")
P2M = MetricInfo("p2m", "m", False, "geometry")
PREC = MetricInfo("prec", "", True, "geometry")
METRICS = {m.name: m for m in (REPRO, TRACK, P2M, PREC)}


def make_table(data: dict, columns=("original", "a", "b"), reference=None, metrics=METRICS) -> ScoreTable:
    """data: {subsequence: {pose_set: (reprojection, track-length, p2m, prec)}}."""
    values = {}
    for sub, per_pose in data.items():
        for pose, vals in per_pose.items():
            for m, v in zip(metrics, vals):
                values[("s", sub, pose, m)] = v
    return ScoreTable("ds", dict(metrics), list(columns), [("s", sub) for sub in data], values,
                      {("s", "001", "b", "p2m"): "no mesh"}, reference)


def test_dense_and_average_ranks_with_ties_and_missing():
    assert dense_ranks({"x": 1.0, "y": 0.5, "z": 0.5, "w": None}, higher_is_better=False) == \
        {"x": 2, "y": 1, "z": 1, "w": None}
    assert dense_ranks({"x": 1.0, "y": 0.5, "z": 2.0}, higher_is_better=True) == {"x": 2, "y": 3, "z": 1}
    assert dense_ranks({"x": 1.0, "y": 1.0 + 1e-13}, higher_is_better=True) == {"x": 1, "y": 1}  # float noise ties
    assert average_ranks({"x": 3.0, "y": 1.0, "z": 1.0, "w": None}, higher_is_better=False) == \
        {"x": 3.0, "y": 1.5, "z": 1.5, "w": None}
    assert dense_ranks({"x": None}, True) == {"x": None}


def test_table_document_ranks_means_and_counts():
    table = make_table({
        "000": {"original": (1.0, 4.0, 0.30, 0.50), "a": (0.8, 4.5, 0.25, 0.60), "b": (0.9, 4.5, 0.35, 0.40)},
        "001": {"original": (1.1, 4.0, 0.30, 0.50), "a": (1.2, 3.0, 0.20, 0.50), "b": (1.0, 5.0, None, 0.55)},
    })
    doc = table_document(table)
    r0, r1 = doc["rows"]
    assert r0["ranks"]["reprojection"] == {"original": 3, "a": 1, "b": 2}  # lower is better
    assert r0["ranks"]["track-length"] == {"original": 2, "a": 1, "b": 1}  # tie for best: both bold
    assert r1["ranks"]["p2m"] == {"original": 2, "a": 1, "b": None}  # missing value: unranked
    assert r1["reasons"] == {"p2m": {"b": "no mesh"}}
    # mean over the common rows only: p2m has a value for every column in 000 only
    mean = mean_row(table)
    assert mean["rows_used"] == {"reprojection": 2, "track-length": 2, "p2m": 1, "prec": 2}
    assert mean["values"]["p2m"] == {"original": pytest.approx(0.30), "a": pytest.approx(0.25),
                                     "b": pytest.approx(0.35)}
    assert mean["values"]["reprojection"]["a"] == pytest.approx(1.0)
    assert mean["ranks"]["reprojection"] == {"original": 3, "a": 2, "b": 1}  # 1.05, 1.0, 0.95
    counts = improved_counts(table)
    assert counts["reprojection"]["a"] == {"improved": 1, "regressed": 1, "equal": 0, "compared": 2, "rows": 2}
    assert counts["track-length"]["b"]["improved"] == 2
    assert counts["p2m"]["b"] == {"improved": 0, "regressed": 1, "equal": 0, "compared": 1, "rows": 2}
    assert counts["prec"]["a"] == {"improved": 1, "regressed": 0, "equal": 1, "compared": 2, "rows": 2}
    assert "original" not in counts["prec"]
    assert [t["family"] for t in doc["tables"]] == ["triangulation", "geometry"]


def test_mean_ranks_tie():
    table = make_table({"000": {"original": (1.0, 4.0, 0.3, 0.5), "a": (0.9, 4.0, 0.3, 0.5),
                                "b": (0.9, 3.0, 0.2, 0.5)}})
    assert mean_row(table)["ranks"]["reprojection"] == {"original": 2, "a": 1, "b": 1}


def test_reference_is_shown_but_never_ranked():
    table = make_table({"000": {"original": (1.0, 4.0, 0.3, 0.5), "a": (0.9, 4.5, 0.25, 0.6),
                                "ground_truth": (0.5, 6.0, 0.1, 0.9)}},
                       columns=("original", "a", "ground_truth"), reference="ground_truth")
    doc = table_document(table)
    assert doc["ranked"] == ["original", "a"] and doc["reference"] == "ground_truth"
    assert doc["rows"][0]["ranks"]["reprojection"] == {"original": 2, "a": 1}
    assert doc["rows"][0]["values"]["reprojection"]["ground_truth"] == 0.5


def test_markdown_and_csv_outputs():
    table = make_table({"000": {"original": (1.0, 4.0, 0.3, 0.5), "a": (0.8, 4.5, 0.25, 0.6),
                                "b": (0.9, 4.2, None, 0.4)}})
    d = table_document(table)
    doc = {"name": "t", "pose_sets": ["original", "a", "b"], "ranked": ["original", "a", "b"],
           "baseline": "original", "metrics": {m: i.to_dict() for m, i in METRICS.items()}, "datasets": [d],
           "summary": {}}
    md = to_markdown(doc)
    assert "reprojection ↓ [px]: a" in md and "track-length ↑ [obs]: original" in md
    assert "**0.8**" in md and "<u>0.9</u>" in md and "| n/a |" in md  # best bold, second underlined
    assert "| reprojection ↓ | 1/1 | 1/1 |" in md  # improved over original
    rows = list(csv.DictReader(io.StringIO(to_csv(doc))))
    assert len(rows) == 2 * 4 * 3  # (one row + the mean row) x metrics x pose sets
    row = next(r for r in rows if r["pose_set"] == "a" and r["metric"] == "reprojection" and r["subsequence"] == "000")
    assert float(row["value"]) == 0.8 and row["rank"] == "1" and row["higher_is_better"] == "False"


def test_relative_change_sign_means_improvement():
    assert relative_change(0.9, 1.0, higher_is_better=False) == pytest.approx(10.0)
    assert relative_change(0.9, 1.0, higher_is_better=True) == pytest.approx(-10.0)
    assert relative_change(None, 1.0, True) is None and relative_change(1.0, 0.0, True) is None


def test_family_tables_groups_known_then_other_then_true():
    metrics = {"x": MetricInfo("x", family="other"), "p2m": P2M, "reprojection": REPRO,
               "true_error": MetricInfo("true_error", kind="true", family="true")}
    assert [t["family"] for t in family_tables(metrics)] == ["triangulation", "geometry", "other", "true"]


# --- vote ------------------------------------------------------------------------------------------------
def test_vote_majority_wins():
    v = majority_vote({"original": {"reprojection": 1.0, "track-length": 4.0, "p2m": 0.3, "prec": 0.5},
                       "a": {"reprojection": 0.9, "track-length": 4.5, "p2m": 0.35, "prec": 0.6},
                       "b": {"reprojection": 0.95, "track-length": 4.1, "p2m": 0.2, "prec": 0.4}},
                      METRICS, ["original", "a", "b"])
    assert v.winner == "a" and v.decided_by == "votes"
    assert v.votes == {"original": 0.0, "a": 3.0, "b": 1.0}
    assert v.metric_winners == {"reprojection": ["a"], "track-length": ["a"], "p2m": ["b"], "prec": ["a"]}


def test_vote_tie_broken_by_normalised_ranks():
    # a and b win two metrics each; a is second on b's metrics, b is last on a's -> a has the lower rank sum
    v = majority_vote({"original": {"reprojection": 1.0, "track-length": 4.2, "p2m": 0.3, "prec": 0.5},
                       "a": {"reprojection": 0.9, "track-length": 4.5, "p2m": 0.25, "prec": 0.55},
                       "b": {"reprojection": 1.1, "track-length": 4.0, "p2m": 0.2, "prec": 0.6}},
                      METRICS, ["original", "a", "b"])
    assert v.votes["a"] == v.votes["b"] == 2.0
    assert v.rank_sum == {"original": pytest.approx(3.0), "a": pytest.approx(1.0), "b": pytest.approx(2.0)}
    assert v.winner == "a" and v.decided_by == "normalised ranks"


def test_vote_split_on_equal_values_and_original_preferred():
    v = majority_vote({"original": {"reprojection": 1.0, "track-length": 4.0},
                       "a": {"reprojection": 1.0, "track-length": 4.0}},
                      {"reprojection": REPRO, "track-length": TRACK}, ["a", "original"])
    assert v.votes == {"a": 1.0, "original": 1.0}  # each metric's vote split in two
    assert v.winner == "original" and v.decided_by == "original preferred"
    v = majority_vote({"a": {"reprojection": 1.0}, "b": {"reprojection": 1.0}}, {"reprojection": REPRO},
                      ["b", "a"])
    assert v.winner == "b" and v.decided_by == "order"


def test_metrics_that_could_not_run_do_not_vote():
    values = {"original": {"reprojection": None, "track-length": None, "p2m": 0.3, "prec": None},
              "a": {"reprojection": None, "track-length": None, "p2m": 0.2, "prec": None}}
    v = majority_vote(values, METRICS, ["original", "a"])
    assert v.voting_metrics == ["p2m"] and v.winner == "a"
    assert set(v.abstained) == {"reprojection", "track-length", "prec"}
    # a candidate without a value for a voting metric cannot win it and counts as last in the tie-break
    v = majority_vote({"original": {"p2m": 0.3, "prec": 0.5}, "a": {"p2m": None, "prec": 0.6}},
                      {"p2m": P2M, "prec": PREC}, ["original", "a"])
    assert v.votes == {"original": 1.0, "a": 1.0} and v.rank_sum == {"original": 1.0, "a": 1.0}
    assert v.winner == "original" and v.decided_by == "original preferred"
    none = majority_vote({"original": {"p2m": None}, "a": {"p2m": None}}, {"p2m": P2M}, ["a", "original"])
    assert none.winner == "original" and none.decided_by == "no metric could vote"


def test_true_errors_never_vote():
    true = MetricInfo("true_error", "m", False, "true", "true")
    v = majority_vote({"original": {"p2m": 0.2, "true_error": 0.5}, "a": {"p2m": 0.3, "true_error": 0.1}},
                      {"p2m": P2M, "true_error": true}, ["original", "a"])
    assert v.winner == "original" and v.voting_metrics == ["p2m"]


def test_extrinsics_winner_majority_then_votes_then_original():
    assert extrinsics_winner(["a", "b", "a"], [{}, {}, {}], ["original", "a", "b"]) == "a"
    assert extrinsics_winner(["a", "b"], [{"a": 3.0}, {"b": 2.0}], ["original", "a", "b"]) == "a"
    assert extrinsics_winner(["a", "original"], [{"a": 2.0}, {"original": 2.0}], ["original", "a"]) == "original"
    assert extrinsics_winner([], [], ["original"]) == "original"
