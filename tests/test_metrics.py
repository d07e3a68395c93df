"""SR / SPL by hand, the L_opt >= 5 subset, per room type, mean and std over runs, the table;
the failure breakdown by hand."""

from __future__ import annotations

import math

import pytest

from toolkit.metrics import (
    LOOP_DISTINCT_STATES,
    EpisodeResult,
    aggregate_failures,
    aggregate_runs,
    failure_breakdown,
    format_table,
    spl,
    summarize,
)


def test_spl_by_hand():
    assert spl(True, 5, 5) == 1.0  # optimal
    assert spl(True, 8, 4) == 0.5  # twice as long as optimal
    assert spl(False, 3, 3) == 0.0  # failed
    assert spl(True, 2, 4) == 1.0  # shorter than "optimal" is capped (max(L, L_opt))
    with pytest.raises(ValueError):
        spl(True, 3, 0)


RESULTS = [
    EpisodeResult(True, 6, 6, "kitchen"),  # optimal, long: spl 1
    EpisodeResult(True, 10, 5, "kitchen"),  # longer than optimal, long: spl 0.5
    EpisodeResult(False, 50, 3, "kitchen"),  # failed (truncated), short
    EpisodeResult(True, 4, 2, "living_room"),  # spl 0.5, short
    EpisodeResult(False, 1, 7, "living_room"),  # Done at the wrong place, long
]


def test_summarize_by_hand():
    s = summarize(RESULTS)
    o = s["overall"]
    assert o["episodes"] == 5 and o["episodes_l5"] == 3
    assert o["sr"] == pytest.approx(3 / 5)
    assert o["spl"] == pytest.approx((1 + 0.5 + 0 + 0.5 + 0) / 5)
    assert o["sr_l5"] == pytest.approx(2 / 3) and o["spl_l5"] == pytest.approx(1.5 / 3)
    k, lr = s["per_room_type"]["kitchen"], s["per_room_type"]["living_room"]
    assert k["sr"] == pytest.approx(2 / 3) and k["spl"] == pytest.approx(1.5 / 3)
    assert k["sr_l5"] == 1.0 and k["spl_l5"] == pytest.approx(0.75)
    assert lr["sr"] == 0.5 and lr["spl"] == 0.25 and lr["sr_l5"] == 0.0 and lr["episodes_l5"] == 1
    assert list(s["per_room_type"]) == ["kitchen", "living_room"]  # constants.ROOM_TYPES order


def test_empty_long_subset_is_none():
    s = summarize([EpisodeResult(True, 2, 2, "bedroom")])
    assert s["overall"]["sr_l5"] is None and s["overall"]["episodes_l5"] == 0
    agg = aggregate_runs([s, s])
    assert agg["overall"]["sr_l5"] is None and agg["overall"]["sr_l5_std"] is None
    assert "-" in format_table(agg)


def test_mean_and_sample_std_over_runs():
    runs = [summarize([EpisodeResult(ok, 4, 4, "kitchen") for ok in oks])
            for oks in ([True, True], [True, False], [False, False])]  # SR 1, 0.5, 0
    agg = aggregate_runs(runs)
    assert agg["runs"] == 3
    assert agg["overall"]["sr"] == pytest.approx(0.5)
    assert agg["overall"]["sr_std"] == pytest.approx(0.5)  # sample std of (1, .5, 0)
    assert agg["per_room_type"]["kitchen"]["spl_std"] == pytest.approx(0.5)
    single = aggregate_runs(runs[:1])
    assert single["overall"]["sr_std"] == 0.0
    with pytest.raises(ValueError):
        aggregate_runs([])


def test_format_table_is_paper_shaped():
    agg = aggregate_runs([summarize(RESULTS), summarize(RESULTS[:4] + [EpisodeResult(True, 7, 7, "living_room")])])
    text = format_table(agg, title="expert")
    lines = text.splitlines()
    assert lines[0] == "expert" and "ALL" in lines[1] and "L_opt>=5" in lines[1]
    rows = [line.split("|")[0].strip() for line in lines if "|" in line]
    assert rows[-3:] == ["kitchen", "living_room", "overall"]
    overall = next(line for line in lines if line.startswith("overall"))
    sr = agg["overall"]["sr"]
    assert f"{100 * sr:.1f}({100 * agg['overall']['sr_std']:.1f})" in overall
    assert f"{agg['overall']['spl']:.3f}(" in overall
    assert not math.isnan(agg["overall"]["spl_std"])


def _ep(outcome, in_view=None, distinct=20, seen=False):
    return EpisodeResult(outcome == "success", 5, 3, "kitchen", outcome=outcome, done_in_view=in_view,
                         distinct_states=distinct, target_seen=seen)


FAILURES = [
    _ep("success", in_view=True, seen=True),
    _ep("success", in_view=True, seen=True),
    _ep("done_not_goal", in_view=True, seen=True),  # Done near the target, not close enough
    _ep("done_not_goal", in_view=False, seen=True),  # saw it earlier, stopped elsewhere
    _ep("done_not_goal", in_view=False, seen=False),
    _ep("timeout", distinct=LOOP_DISTINCT_STATES - 1, seen=False),  # looping
    _ep("timeout", distinct=LOOP_DISTINCT_STATES, seen=True),  # wandering, not looping
    _ep("timeout", distinct=3, seen=False),  # looping
]


def test_failure_breakdown_by_hand():
    f = failure_breakdown(FAILURES)
    assert f["episodes"] == 8
    assert f["success"] == 2 / 8 and f["done_not_goal"] == 3 / 8 and f["timeout"] == 3 / 8
    assert f["done_target_out_of_view"] == 2 / 8  # of all episodes, a subset of done_not_goal
    assert f["looping"] == 2 / 8  # fewer than LOOP_DISTINCT_STATES distinct states
    assert f["failures_target_seen"] == 3 / 6  # of the 6 failures, not of all episodes
    assert failure_breakdown(FAILURES[:2])["failures_target_seen"] is None  # nothing failed


def test_failure_breakdown_missing_fields():
    # an unrecorded detection (dataset without detections) makes only its fractions unknown
    f = failure_breakdown([_ep("done_not_goal", in_view=None, seen=None), _ep("timeout", distinct=None)])
    assert f["done_not_goal"] == 0.5 and f["timeout"] == 0.5
    assert f["done_target_out_of_view"] is None and f["looping"] is None and f["failures_target_seen"] is None
    with pytest.raises(ValueError, match="outcome"):
        failure_breakdown(RESULTS)  # old-style results (no outcome) still construct, but do not break down
    with pytest.raises(ValueError):
        failure_breakdown([])
    with pytest.raises(ValueError, match="contradicts"):
        EpisodeResult(True, 3, 3, "kitchen", outcome="timeout")
    with pytest.raises(ValueError, match="outcome must be"):
        EpisodeResult(False, 3, 3, "kitchen", outcome="lost")


def test_aggregate_failures_is_the_mean_over_runs():
    a = failure_breakdown(FAILURES)
    b = failure_breakdown([_ep("success")] * 8)  # nothing failed: failures_target_seen None
    agg = aggregate_failures([a, b])
    assert agg["runs"] == 2 and agg["episodes"] == 8
    assert agg["success"] == pytest.approx((2 / 8 + 1) / 2)
    assert agg["timeout"] == pytest.approx(3 / 16) and agg["looping"] == pytest.approx(1 / 8)
    assert agg["failures_target_seen"] == 0.5  # over the runs where it is defined
    with pytest.raises(ValueError):
        aggregate_failures([])


def test_format_table_failure_line():
    agg = aggregate_runs([summarize(FAILURES)])
    assert "Ends:" not in format_table(agg)  # callers without failures get the table unchanged
    agg["failures"] = aggregate_failures([failure_breakdown(FAILURES)])
    last = format_table(agg, title="t").splitlines()[-1]
    assert last.startswith("Ends: success 25.0%, Done off goal 37.5% (target not in view 25.0%)")
    assert "timeout 37.5%" in last and "25.0%);" in last and "target seen in 50.0% of failures" in last
