"""The selection rules (majority, borda, spread, family) and "too close to call" on hand-made metric values."""
from __future__ import annotations

import pytest

from drivepose.bench.leaderboard import MetricInfo
from drivepose.bench.vote import SELECT_RULES, select_winner

REPRO = MetricInfo("reprojection", "px", False, "triangulation")
TRACK = MetricInfo("track-length", "obs", True, "triangulation")
P2M = MetricInfo("p2m", "m", False, "geometry")
PREC = MetricInfo("prec", "", True, "geometry")
PSNR = MetricInfo("psnr", "dB", True, "nvs")
METRICS = {m.name: m for m in (REPRO, TRACK, P2M, PREC, PSNR)}
NAMES = list(METRICS)


def values(**rows):
    return {c: dict(zip(NAMES, v)) for c, v in rows.items()}


# `a` wins three metrics by a hair; `b` is close behind there and ahead by a hair on the other two.
NARROW = values(original=(1.20, 3.5, 0.40, 0.40, 19.0),
                a=(0.900, 4.50, 0.300, 0.500, 20.10),
                b=(0.901, 4.49, 0.299, 0.501, 20.09))
# `a` wins reprojection, track length and PSNR by a little; `b` wins P2M and Prec by a lot.
BROAD = values(original=(1.20, 3.5, 0.40, 0.40, 19.0),
               a=(0.90, 4.50, 0.31, 0.49, 20.5),
               b=(0.99, 4.05, 0.20, 0.70, 20.1))
CANDIDATES = ["original", "a", "b"]


def test_majority_counts_wins_and_spread_counts_how_far():
    maj = select_winner(BROAD, METRICS, CANDIDATES, "majority", tolerance=0)
    assert maj.winner == "a" and maj.scores == {"original": 0.0, "a": 3.0, "b": 2.0}
    spread = select_winner(BROAD, METRICS, CANDIDATES, "spread", tolerance=0)
    # per metric: distance from the best over the best-to-worst spread (original is the worst everywhere)
    assert spread.scores["a"] == pytest.approx(0 + 0 + 0.11 / 0.20 + 0.21 / 0.30 + 0)
    assert spread.scores["b"] == pytest.approx(0.09 / 0.30 + 0.45 / 1.0 + 0 + 0 + 0.4 / 1.5)
    assert spread.scores["original"] == pytest.approx(5.0)
    assert spread.winner == "b" and spread.decided_by == "spread sum"


def test_borda_is_the_lowest_normalised_rank_sum():
    v = select_winner(BROAD, METRICS, CANDIDATES, "borda", tolerance=0)
    assert v.scores == {"original": pytest.approx(5.0), "a": pytest.approx(1.0), "b": pytest.approx(1.5)}
    assert v.winner == "a" and v.decided_by == "rank sum"


def test_family_gives_each_family_one_vote():
    # a wins triangulation (both metrics) and nvs, b wins geometry: families 2 to 1 for a
    v = select_winner(BROAD, METRICS, CANDIDATES, "family", tolerance=0)
    assert v.scores == {"original": 0.0, "a": 2.0, "b": 1.0} and v.winner == "a"
    # without the NVS metric the two families tie; so do the metric votes (2 each) and the rank sums (1 each),
    # so the order of the candidates decides
    no_nvs = {m: i for m, i in METRICS.items() if m != "psnr"}
    v = select_winner(BROAD, no_nvs, ["original", "b", "a"], "family", tolerance=0)
    assert v.scores == {"original": 0.0, "b": 1.0, "a": 1.0} and v.winner == "b" and v.decided_by == "order"


@pytest.mark.parametrize("rule", SELECT_RULES)
def test_candidates_within_the_tolerance_are_too_close_to_call(rule):
    narrow = select_winner(NARROW, METRICS, CANDIDATES, rule, tolerance=0.01)
    assert narrow.too_close == ["b" if narrow.winner == "a" else "a"]
    assert narrow.to_dict()["too_close_to_call"] is True
    clear = values(original=(1.0, 4.0, 0.3, 0.5, 20.0), a=(0.5, 6.0, 0.1, 0.9, 25.0))
    v = select_winner(clear, METRICS, ["original", "a"], rule, tolerance=0.01)
    assert v.winner == "a" and v.too_close == [] and v.to_dict()["too_close_to_call"] is False


def test_no_tolerance_never_calls_too_close_and_ties_stay_with_original():
    v = select_winner(NARROW, METRICS, CANDIDATES, "majority", tolerance=0)
    assert v.too_close == []
    same = values(original=(1.0, 4.0, 0.3, 0.5, 20.0), a=(1.0, 4.0, 0.3, 0.5, 20.0))
    v = select_winner(same, METRICS, ["original", "a"], "majority")
    assert v.winner == "original" and v.too_close == ["a"]


def test_unknown_rule_is_refused():
    with pytest.raises(ValueError, match="unknown selection rule"):
        select_winner(BROAD, METRICS, ["original", "a"], "best-guess")


def test_truly_best_is_the_lowest_pixel_error_with_the_lidar_error_deciding_near_ties():
    from drivepose.bench.truth import truly_best

    errors = {"a": {"true_pixel_px": 1.000, "true_lidar_m": 0.05, "true_error": 0.10},
              "b": {"true_pixel_px": 1.005, "true_lidar_m": 0.02, "true_error": 0.20},  # within 1 % of a's pixels
              "c": {"true_pixel_px": 1.500, "true_lidar_m": 0.01, "true_error": 0.05}}
    assert truly_best(errors) == ["b"]
    assert truly_best(errors, "lidar") == ["c"] and truly_best(errors, "true_error") == ["c"]
    far = {**errors, "b": {**errors["b"], "true_pixel_px": 1.2}}
    assert truly_best(far) == ["a"]
    # no pixel error (a scene without cameras): the LiDAR error decides
    no_pixels = {c: {**e, "true_pixel_px": None} for c, e in errors.items()}
    assert truly_best(no_pixels) == ["c"]
    assert truly_best({"a": {"true_pixel_px": 1.0}, "b": {"true_pixel_px": 1.0}}) == ["a", "b"]
    assert truly_best({}) == []
