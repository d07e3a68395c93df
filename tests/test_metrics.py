"""SR / SPL by hand, the L_opt >= 5 subset, per room type, mean and std over runs, the table."""

from __future__ import annotations

import math

import pytest

from toolkit.metrics import EpisodeResult, aggregate_runs, format_table, spl, summarize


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
