"""SR / SPL by hand, the L_opt >= 5 subset, per room type and L_opt bucket, mean and std over
runs, the table; the failure breakdown, SoftSPL and the distance to success by hand."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from toolkit.metrics import (
    L_OPT_BUCKETS,
    LOOP_DISTINCT_STATES,
    EpisodeResult,
    aggregate_failures,
    aggregate_runs,
    distance_to_success,
    failure_breakdown,
    format_table,
    l_opt_bucket,
    soft_spl,
    spl,
    spl_values,
    summarize,
)
from toolkit.offline.dataset import SceneInfo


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
    main_table = lines[: next(i for i, line in enumerate(lines) if line.startswith("SR in %"))]
    rows = [line.split("|")[0].strip() for line in main_table if "|" in line]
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


# ---------------------------------------------------------------------- the field's other metrics
def test_soft_spl_by_hand():
    # (dts at the end, length L, L_opt): d_0 = L_opt - 1 optimal actions before Done
    assert soft_spl(0, 5, 5) == 1.0  # success on an optimal path: SPL 1
    assert soft_spl(0, 8, 4) == 0.5 == spl(True, 8, 4)  # on a success SoftSPL is SPL
    assert soft_spl(2, 10, 5) == 0.25  # progress 1 - 2/4 = 0.5, efficiency 5/10
    assert soft_spl(1, 3, 5) == 0.75  # progress 3/4; shorter than L_opt: efficiency 1
    assert soft_spl(4, 1, 5) == 0.0  # Done at the start: no progress
    assert soft_spl(6, 20, 5) == 0.0  # ended further away than it started: clipped to 0
    assert soft_spl(-1, 3, 5) == 0.0  # target unreachable from the final state
    assert soft_spl(1, 3, 2) == 0.0  # d_0 = 1, one action left at the end
    got = soft_spl(np.array([0, 2, 6]), np.array([8, 10, 20]), np.array([4, 5, 5]))
    assert got.tolist() == [0.5, 0.25, 0.0]
    assert spl_values(np.array([1, 0, 1]), np.array([8, 3, 2]), np.array([4, 3, 4])).tolist() == [0.5, 0.0, 1.0]
    with pytest.raises(ValueError):
        soft_spl(0, 3, 0)


def _two_room_dataset():
    """Room 0: states 0-3 at (0, 0), (0.25, 0), (0.5, 0), (0.5, 0.25); target 3's only goal
    is state 3, target 5's are states 0 and 2. Room 1: states 4, 5 at (0, 0), (1, 1); target
    3's goal is state 5, and from state 4 it is unreachable (distance -1)."""
    states = np.array([[0, 0, 0, 0], [0.25, 0, 0, 0], [0.5, 0, 0, 0], [0.5, 0.25, 0, 0],
                       [0, 0, 0, 0], [1, 1, 0, 0]], np.float32)
    goal = np.zeros((6, 22), bool)
    goal[3, 3] = goal[0, 5] = goal[2, 5] = goal[5, 3] = True
    distance = np.full((6, 22), -1, np.int16)
    distance[:4, 3] = [4, 3, 2, 1]
    distance[:4, 5] = [1, 2, 1, 2]
    distance[5, 3] = 1
    scenes = [SceneInfo("r0", "kitchen", "test", 0, 0, 4, "{}"), SceneInfo("r1", "kitchen", "test", 1, 4, 2, "{}")]
    return SimpleNamespace(states=states, goal=goal, distance=distance, scenes=scenes,
                           scene_of_state=np.array([0, 0, 0, 0, 1, 1], np.int32))


def test_distance_to_success_by_hand():
    ds = _two_room_dataset()
    dts, dts_m = distance_to_success(ds, [0, 3, 1, 3, 4, 5], [3, 3, 5, 5, 3, 3])
    assert dts.tolist() == [3, 0, 1, 1, -1, 0]  # distance - 1; -1 where unreachable
    assert dts_m == pytest.approx([math.hypot(0.5, 0.25), 0.0, 0.25, 0.25, math.sqrt(2), 0.0])
    # state 3 for target 5: the nearer of (0, 0) and (0.5, 0) is 0.25 away; state 4 for
    # target 3: its own room's goal at (1, 1), not room 0's at (0.5, 0.25)


def test_l_opt_buckets():
    assert L_OPT_BUCKETS == (1, 5, 10)
    assert [l_opt_bucket(n) for n in (1, 4, 5, 9, 10, 60)] == ["1-4", "1-4", "5-9", "5-9", "10+", "10+"]
    with pytest.raises(ValueError):
        l_opt_bucket(0)
    s = summarize(RESULTS)["per_l_opt"]  # L_opt 6, 5, 3, 2, 7
    assert list(s) == ["1-4", "5-9", "10+"]
    assert s["1-4"]["episodes"] == 2 and s["1-4"]["sr"] == 0.5 and s["1-4"]["spl"] == 0.25
    assert s["5-9"]["episodes"] == 3 and s["5-9"]["sr"] == pytest.approx(2 / 3) and s["5-9"]["spl"] == 0.5
    assert s["10+"]["episodes"] == 0 and s["10+"]["sr"] is None


def _rich(success, length, l_opt, dts, dts_m, room="kitchen"):
    return EpisodeResult(success, length, l_opt, room, outcome="success" if success else "timeout",
                         dts=dts, dts_m=dts_m, soft_spl=soft_spl(-1 if dts is None else dts, length, l_opt))


def test_summary_of_soft_spl_and_distance_to_success():
    run = [_rich(True, 8, 4, 0, 0.0), _rich(False, 10, 5, 2, 0.5), _rich(False, 50, 12, None, 1.0)]
    o = summarize(run)["overall"]
    assert o["soft_spl"] == pytest.approx((0.5 + 0.25 + 0.0) / 3)
    assert o["dts"] == 1.0  # over the episodes where it is defined: (0 + 2) / 2
    assert o["dts_m"] == 0.5
    assert summarize(RESULTS)["overall"]["soft_spl"] is None  # not recorded
    agg = aggregate_runs([summarize(run), summarize(run[:2])])
    assert agg["overall"]["dts_m"] == pytest.approx(0.375) and agg["overall"]["dts_m_std"] == pytest.approx(
        math.sqrt(2 * 0.125**2))
    assert agg["per_l_opt"]["10+"]["sr"] is None  # the second run has no 10+ episode


def test_format_table_single_run_and_new_sections():
    run = [_rich(True, 8, 4, 0, 0.0), _rich(False, 10, 5, 2, 0.5)]
    agg = aggregate_runs([summarize(run)])
    agg["intervals"] = {"level": 0.95, "resamples": 10000, "rooms": 3, "sr": {"low": 0.25, "high": 0.75},
                        "spl": {"low": 0.1, "high": 0.4}}
    agg["failures"] = aggregate_failures([failure_breakdown(run)])
    lines = format_table(agg).splitlines()
    overall = next(line for line in lines if line.startswith("overall"))
    assert "50.0(-)" in overall and "0.250(-)" in overall and "(0.0)" not in overall  # one run: no spread
    assert "95% interval (bootstrap over the 3 room(s), then their episodes; 10,000 resamples): " \
           "SR [25.0, 75.0], SPL [0.100, 0.400]" in lines
    buckets = [line.split("|")[0].strip() for line in lines if line[:4] in ("1-4 ", "5-9 ", "10+ ")]
    assert buckets == ["1-4", "5-9", "10+"]
    second = [line for line in lines if line.startswith("overall")][1]  # the L_opt table's overall row
    assert "0.375(-)" in second and "1.00(-)" in second and "0.25(-)" in second  # SoftSPL, dts, dts_m
    assert lines[-1].startswith("Ends:")
    two = aggregate_runs([summarize(run), summarize(run)])
    assert "50.0(0.0)" in format_table(two)  # two identical runs: a spread of 0, shown as such
