"""Selection of the best pose set per subsequence (four rules; `spread` by default), and the `selected` pose set
built from it.

The majority vote (the paper's rule; docs/bench.md):
1. Candidates: the benchmark's pose sets except the reference (`ground_truth`), which never votes nor wins.
2. Each ground-truth-free metric with a value for at least one candidate in the subsequence casts one vote for the
   candidate with its best value (lower or higher, as the metric says); a tie for the best value splits the vote
   equally. A metric without any value there (could not run) does not vote.
3. The winner has the most votes. Ties are broken by the lowest sum over the voting metrics of normalised ranks
   ((average rank - 1) / (n - 1) among the candidates with a value, 0 = best, 1 = worst; a candidate without a value
   for a voting metric counts 1), then by preferring `original` (an undecided vote changes nothing), then by the
   order of the pose sets in the benchmark.
4. No voting metric: `original` is selected.

The other rules (`select_winner(rule=...)`), over the same voting metrics, ties broken as above (votes, normalised
ranks, `original`, order):
- `borda`: the lowest sum of normalised ranks (a rank-sum rule);
- `spread` (the default: it picked the truly best candidate most often over 72 mixed-candidate choices,
  benchmarks/mixtures.py): the lowest sum over the metrics of (distance from the best value) / (best-to-worst
  spread among the candidates), so a metric whose values are nearly equal weighs little;
- `family`: each metric family (triangulation, geometry, NVS) casts one vote, for its own majority-vote winner.

Too close to call: a candidate that would win if each of its metric values were better, and the winner's worse, by
the tolerance (relative, `CLOSE_TOLERANCE`, the metrics' measured run-to-run spread). The winner is still selected;
the vote records the contenders.

The `selected` pose set of a scene: extrinsics of the pose set that wins the most subsequences (ties: most votes in
total, then `original`, then order); trajectory: on each subsequence's time range the winner's `T_world_from_rig`
(at the `original` rig timestamps; a timestamp in several subsequences takes the one starting first), `original`
elsewhere. A sensor with per-frame poses in any pose set involved gets per-frame poses: each frame takes the
`T_world_from_sensor` of its subsequence's winner (of `original` outside). Note: where a subsequence's winner is
not the extrinsics' winner, `selected` combines poses that were not scored together.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .leaderboard import MetricInfo, _sorted_groups, average_ranks
from .spec import BASELINE, SELECTED

BENCH_METHOD = "bench-vote"


SELECT_RULES = ("majority", "borda", "spread", "family")
DEFAULT_RULE = "spread"  # measured best over mixed candidates (docs/bench.md, "How good the selection is")
# Relative change of a metric value within which two candidates count as indistinguishable: fresh runs of the same
# metric on the same scene differ by up to 0.9 % (benchmarks/README.md, the executors' table).
CLOSE_TOLERANCE = 0.01


@dataclass
class VoteResult:
    winner: str
    votes: dict[str, float]
    rank_sum: dict[str, float]
    metric_winners: dict[str, list[str]]  # voting metric -> its best candidate(s)
    abstained: dict[str, str]  # metric -> why it did not vote
    decided_by: str  # 'votes' | 'normalised ranks' | 'original preferred' | 'order' | 'no metric could vote' ...
    candidates: list[str] = field(default_factory=list)
    rule: str = DEFAULT_RULE
    scores: dict[str, float] = field(default_factory=dict)  # what the rule ranks by (see `rule_score_name`)
    too_close: list[str] = field(default_factory=list)  # other candidates a change within the tolerance makes win

    @property
    def voting_metrics(self) -> list[str]:
        return list(self.metric_winners)

    def to_dict(self) -> dict[str, Any]:
        return {"winner": self.winner, "votes": self.votes, "rank_sum": self.rank_sum,
                "metric_winners": self.metric_winners, "voting_metrics": self.voting_metrics,
                "abstained": self.abstained, "decided_by": self.decided_by, "candidates": self.candidates,
                "rule": self.rule, "score_name": rule_score_name(self.rule), "scores": self.scores,
                "too_close": self.too_close, "too_close_to_call": bool(self.too_close)}


def rule_score_name(rule: str) -> str:
    return {"majority": "votes", "borda": "rank sum", "spread": "spread sum", "family": "family votes"}[rule]


def select_winner(values: Mapping[str, Mapping[str, float | None]], metrics: Mapping[str, MetricInfo],
                  candidates: Sequence[str], rule: str = DEFAULT_RULE, baseline: str = BASELINE,
                  tolerance: float = CLOSE_TOLERANCE) -> VoteResult:
    """The winner among `candidates` by `rule` (docs/bench.md, "Selection rules"), and the candidates that are too
    close to call: those that would win if every metric value of theirs were better, and the winner's worse, by
    `tolerance` (relative). Only metrics of kind 'proxy' take part."""
    result = _apply_rule(values, metrics, candidates, rule, baseline)
    if tolerance > 0 and result.metric_winners:
        result.too_close = [c for c in result.candidates if c != result.winner and _apply_rule(
            _shifted(values, metrics, favour=c, against=result.winner, tolerance=tolerance), metrics, candidates,
            rule, baseline).winner == c]
    return result


def _shifted(values: Mapping[str, Mapping[str, float | None]], metrics: Mapping[str, MetricInfo], favour: str,
             against: str, tolerance: float) -> dict[str, dict[str, float | None]]:
    out = {c: dict(v) for c, v in values.items()}
    for m, info in metrics.items():
        sign = 1.0 if info.higher_is_better else -1.0
        for c, direction in ((favour, sign), (against, -sign)):
            v = out.get(c, {}).get(m)
            if v is not None:
                out[c][m] = v + direction * tolerance * abs(v)
    return out


def _apply_rule(values: Mapping[str, Mapping[str, float | None]], metrics: Mapping[str, MetricInfo],
                candidates: Sequence[str], rule: str, baseline: str) -> VoteResult:
    if rule not in SELECT_RULES:
        raise ValueError(f"unknown selection rule {rule!r}: use one of {', '.join(SELECT_RULES)}")
    result = majority_vote(values, metrics, candidates, baseline)
    result.rule = rule
    if rule == "majority" or not result.metric_winners:
        result.scores = dict(result.votes)
        return result
    proxy = {m: i for m, i in metrics.items() if i.kind == "proxy" and m in result.metric_winners}
    if rule == "borda":
        scores, lower = dict(result.rank_sum), True
    elif rule == "spread":
        scores, lower = _spread_sum(values, proxy, result.candidates), True
    else:
        scores, lower = _family_votes(values, proxy, result.candidates, baseline), False
    result.scores = {c: round(v, 9) for c, v in scores.items()}
    result.winner, result.decided_by = _best(result.scores, lower, result, baseline)
    return result


def _best(scores: Mapping[str, float], lower: bool, result: VoteResult, baseline: str) -> tuple[str, str]:
    """The candidate with the best score; ties: most votes, then lowest rank sum, then `baseline`, then order."""
    top = (min if lower else max)(scores.values())
    tied = [c for c in result.candidates if abs(scores[c] - top) < 1e-9]
    decided = rule_score_name(result.rule)
    for key, name, low in ((result.votes, "votes", False), (result.rank_sum, "normalised ranks", True)):
        if len(tied) > 1:
            best = (min if low else max)(key[c] for c in tied)
            tied = [c for c in tied if abs(key[c] - best) < 1e-9]
            decided = name
    if len(tied) > 1:
        if baseline in tied:
            return baseline, "original preferred"
        return tied[0], "order"
    return tied[0], decided


def _spread_sum(values: Mapping[str, Mapping[str, float | None]], proxy: Mapping[str, MetricInfo],
                candidates: Sequence[str]) -> dict[str, float]:
    """Per metric, each candidate's distance from the best value divided by the spread (best to worst) among the
    candidates, 0 = best, 1 = worst or no value; summed over the metrics. Unlike ranks it keeps how far apart the
    values are."""
    total = {c: 0.0 for c in candidates}
    for m, info in proxy.items():
        column = {c: values.get(c, {}).get(m) for c in candidates}
        known = [v for v in column.values() if v is not None]
        best, worst = (max(known), min(known)) if info.higher_is_better else (min(known), max(known))
        spread = abs(worst - best)
        for c, v in column.items():
            total[c] += 1.0 if v is None else (abs(v - best) / spread if spread > 0 else 0.0)
    return total


def _family_votes(values: Mapping[str, Mapping[str, float | None]], proxy: Mapping[str, MetricInfo],
                  candidates: Sequence[str], baseline: str) -> dict[str, float]:
    """One vote per metric family (triangulation, geometry, NVS ...): the majority vote of that family's metrics,
    so a family with more metrics does not outvote the others."""
    families: dict[str, dict[str, MetricInfo]] = {}
    for m, info in proxy.items():
        families.setdefault(info.family, {})[m] = info
    votes = {c: 0.0 for c in candidates}
    for members in families.values():
        votes[majority_vote(values, members, candidates, baseline).winner] += 1.0
    return votes


def majority_vote(values: Mapping[str, Mapping[str, float | None]], metrics: Mapping[str, MetricInfo],
                  candidates: Sequence[str], baseline: str = BASELINE) -> VoteResult:
    """`values[pose_set][metric]` (None = could not run) -> the winner among `candidates` (see the module rule).

    Only metrics of kind 'proxy' vote (true errors against ground truth never do)."""
    candidates = list(dict.fromkeys(candidates))
    if not candidates:
        raise ValueError("no candidate pose sets to vote on")
    votes = {c: 0.0 for c in candidates}
    rank_sum = {c: 0.0 for c in candidates}
    winners: dict[str, list[str]] = {}
    abstained: dict[str, str] = {}
    for m, info in metrics.items():
        if info.kind != "proxy":
            continue
        column = {c: values.get(c, {}).get(m) for c in candidates}
        groups = _sorted_groups(column, info.higher_is_better)
        if not groups:
            abstained[m] = "no value for any candidate"
            continue
        best = groups[0]
        winners[m] = best
        for c in best:
            votes[c] += 1.0 / len(best)
        ranks = average_ranks(column, info.higher_is_better)
        n = sum(1 for r in ranks.values() if r is not None)
        for c in candidates:
            r = ranks[c]
            rank_sum[c] += 1.0 if r is None else (0.0 if n == 1 else (r - 1.0) / (n - 1.0))
    if not winners:
        winner = baseline if baseline in candidates else candidates[0]
        return VoteResult(winner, votes, rank_sum, winners, abstained, "no metric could vote", candidates)
    top = max(votes.values())
    tied = [c for c in candidates if abs(votes[c] - top) < 1e-9]
    decided = "votes"
    if len(tied) > 1:
        low = min(rank_sum[c] for c in tied)
        tied = [c for c in tied if abs(rank_sum[c] - low) < 1e-9]
        decided = "normalised ranks"
    if len(tied) > 1:
        if baseline in tied:
            tied = [baseline]
            decided = "original preferred"
        else:
            decided = "order"
    return VoteResult(tied[0], {c: round(v, 9) for c, v in votes.items()},
                      {c: round(v, 9) for c, v in rank_sum.items()}, winners, abstained, decided, candidates)


def extrinsics_winner(winners: Sequence[str], votes: Sequence[Mapping[str, float]], order: Sequence[str],
                      baseline: str = BASELINE) -> str:
    """The pose set winning the most subsequences; ties: most votes in total, then `baseline`, then `order`."""
    if not winners:
        return baseline
    wins = {c: winners.count(c) for c in dict.fromkeys(winners)}
    top = max(wins.values())
    tied = [c for c in wins if wins[c] == top]
    if len(tied) > 1:
        total = {c: sum(v.get(c, 0.0) for v in votes) for c in tied}
        best = max(total.values())
        tied = [c for c in tied if abs(total[c] - best) < 1e-9]
    if len(tied) > 1 and baseline in tied:
        return baseline
    rank = {c: i for i, c in enumerate(order)}
    return sorted(tied, key=lambda c: rank.get(c, len(rank)))[0]


def build_selected(scene: Any, winners: Mapping[str, str], extrinsics_from: str, name: str = SELECTED,
                   baseline: str = BASELINE, metadata: Mapping[str, Any] | None = None) -> Any:
    """The `selected` pose set of `scene` from the per-subsequence winners (`{subsequence id: pose set}`; the id
    'all' stands for the whole scene) and the extrinsics' winner (see the module rule)."""
    from ..model import PoseSet, Trajectory

    base = scene.pose_set(baseline)
    subs = {s.id: s for s in scene.subsequences()}
    spans = []  # (start_ns, end_ns, pose set) in the scene's subsequence order
    for sub_id, pose_name in winners.items():
        if sub_id in subs:
            spans.append((subs[sub_id].start_ns, subs[sub_id].end_ns, pose_name))
        else:  # the whole scene
            spans.append((base.trajectory.start_ns, base.trajectory.end_ns, pose_name))
    spans.sort(key=lambda x: x[0])  # a time in several subsequences takes the earliest-starting one

    def owner(t: np.ndarray) -> np.ndarray:
        """Index into `spans` of the first span containing each time, -1 for none."""
        idx = np.full(len(t), -1, dtype=np.int64)
        for i, (a, b, _) in enumerate(spans):
            idx[(idx < 0) & (t >= a) & (t <= b)] = i
        return idx

    def assemble(t: np.ndarray, poses_of: Any) -> np.ndarray:
        idx = owner(t)
        T = poses_of(base, t)
        for i, (_, _, pose_name) in enumerate(spans):
            mask = idx == i
            if mask.any() and pose_name != baseline:
                T[mask] = poses_of(scene.pose_set(pose_name), t[mask])
        return T

    t_rig = base.trajectory.timestamps_ns
    T_rig = assemble(t_rig, lambda ps, t: ps.T_world_from_rig(t, outside="clamp"))
    ext_ps = scene.pose_set(extrinsics_from)
    involved = {p for _, _, p in spans} | {extrinsics_from, baseline}
    overridden = sorted({s for p in involved for s in scene.pose_set(p).sensor_trajectories})
    sensor_trajectories = {}
    for s in overridden:
        t = scene.frames(s).timestamps_ns
        T = assemble(t, lambda ps, tt, s=s: ps.T_world_from_sensor(s, tt, outside="clamp"))
        sensor_trajectories[s] = Trajectory(t, T, where=f"pose set {name}: {s}")
    meta = {"method": BENCH_METHOD, "extrinsics_from": extrinsics_from,
            "subsequences": {k: v for k, v in winners.items()}, **(metadata or {})}
    return PoseSet(name, base.reference_sensor, {s: T.copy() for s, T in ext_ps.extrinsics.items()},
                   Trajectory(t_rig, T_rig, where=f"pose set {name}: trajectory"), sensor_trajectories, meta)


__all__ = ["VoteResult", "select_winner", "SELECT_RULES", "DEFAULT_RULE", "CLOSE_TOLERANCE", "majority_vote",
           "extrinsics_winner", "build_selected", "BENCH_METHOD"]
