"""SR, SPL and their L_opt >= 5 subset, per room type and overall; mean and std over runs.

The paper's Section 4.2: ``SR = mean(S_n)`` and ``SPL = mean(S_n * L_opt / max(L_n, L_opt))``,
where ``L_n`` counts the actions of episode n *including Done* and ``L_opt`` is
``distance[start, target]`` (also counting Done). The "L_opt >= 5" columns repeat SR and SPL
on the episodes with ``L_opt >= constants.LONG_EPISODE_L_OPT`` only.

Over repeated runs the paper reports "variances in parentheses"; the numbers it prints
(e.g. SR 80.0(0.8), SPL 0.456(0.005)) are on the scale of a standard deviation, so we report
the *sample* standard deviation over runs (``ddof=1``: the runs are a sample of the agent's
behaviour); it is 0 for a single run. A metric over an empty subset (no episode with
L_opt >= 5) is ``None``, and a table shows it as ``-``.

:func:`failure_breakdown` says how episodes end: success, Done away from a goal (and whether
the target was in view there), or the step limit (and whether the agent was looping), with
the share of failures in which the target was detected at some step.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from toolkit.constants import LONG_EPISODE_L_OPT, ROOM_TYPES

METRICS = ("sr", "spl", "sr_l5", "spl_l5")
# How an episode ends: Done at a goal, Done anywhere else, or the step limit.
OUTCOMES = ("success", "done_not_goal", "timeout")
# A timed-out episode that visited fewer distinct states than this is "looping": a fifth of
# the 50-step limit (10 states: e.g. turning in place visits only 8 rotations x 1 horizon).
LOOP_DISTINCT_STATES = 10
FAILURE_KEYS = ("success", "done_not_goal", "done_target_out_of_view", "timeout", "looping",
                "failures_target_seen")


@dataclass(frozen=True)
class EpisodeResult:
    """One played episode. ``length`` counts actions including Done.

    The failure fields (``None``: not recorded, as by older callers or a dataset opened
    without detections): ``outcome`` one of :data:`OUTCOMES`; ``done_in_view`` whether the
    target was detected at the state where Done was played (``None`` without a Done);
    ``distinct_states`` how many different states the episode visited (start included);
    ``target_seen`` whether the target was detected at any visited state.
    """

    success: bool
    length: int
    l_opt: int
    room_type: str
    scene: str = ""
    target: int = -1
    start: int = -1
    outcome: str | None = None
    done_in_view: bool | None = None
    distinct_states: int | None = None
    target_seen: bool | None = None

    def __post_init__(self) -> None:
        if self.outcome is not None:
            if self.outcome not in OUTCOMES:
                raise ValueError(f"outcome must be one of {OUTCOMES} (got {self.outcome!r})")
            if (self.outcome == "success") != bool(self.success):
                raise ValueError(f"outcome {self.outcome!r} contradicts success={self.success}")


def spl(success: bool, length: int, l_opt: int) -> float:
    """Success weighted by path length: ``success * l_opt / max(length, l_opt)``."""
    if l_opt < 1:
        raise ValueError(f"l_opt must be at least 1 (got {l_opt})")
    return float(success) * l_opt / max(length, l_opt)


def _rates(results: Sequence[EpisodeResult]) -> tuple[float | None, float | None]:
    if not results:
        return None, None
    sr = sum(bool(r.success) for r in results) / len(results)
    return sr, sum(spl(r.success, r.length, r.l_opt) for r in results) / len(results)


def _summary(results: Sequence[EpisodeResult]) -> dict:
    long = [r for r in results if r.l_opt >= LONG_EPISODE_L_OPT]
    sr, spl_ = _rates(results)
    sr_l5, spl_l5 = _rates(long)
    return {"sr": sr, "spl": spl_, "sr_l5": sr_l5, "spl_l5": spl_l5,
            "episodes": len(results), "episodes_l5": len(long)}


def _room_order(names: Iterable[str]) -> list[str]:
    names = set(names)
    known = [r for r in ROOM_TYPES if r in names]
    return known + sorted(names - set(known))


def summarize(results: Sequence[EpisodeResult]) -> dict:
    """``{"overall": {...}, "per_room_type": {type: {...}}}`` for one run.

    Each metrics object: sr, spl, sr_l5, spl_l5 (fractions in [0, 1], ``None`` on an empty
    subset), episodes, episodes_l5.
    """
    results = list(results)
    rooms = _room_order(r.room_type for r in results)
    return {
        "overall": _summary(results),
        "per_room_type": {t: _summary([r for r in results if r.room_type == t]) for t in rooms},
    }


def _mean_std(values: list[float | None]) -> tuple[float | None, float | None]:
    if not values or any(v is None for v in values):
        return None, None
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, 0.0
    var = sum((v - mean) ** 2 for v in values) / (len(values) - 1)
    return mean, math.sqrt(var)


def _aggregate(objs: list[dict]) -> dict:
    out: dict = {}
    for m in METRICS:
        out[m], out[f"{m}_std"] = _mean_std([o[m] for o in objs])
    out["episodes"] = objs[0]["episodes"]
    out["episodes_l5"] = objs[0]["episodes_l5"]
    return out


def aggregate_runs(summaries: Sequence[dict]) -> dict:
    """Mean and sample std (``<metric>_std``) of every metric over runs of the same episodes.

    Returns ``{"overall": {...}, "per_room_type": {...}, "runs": R}``.
    """
    summaries = list(summaries)
    if not summaries:
        raise ValueError("aggregate_runs needs at least one run")
    rooms = _room_order(t for s in summaries for t in s["per_room_type"])
    return {
        "overall": _aggregate([s["overall"] for s in summaries]),
        "per_room_type": {t: _aggregate([s["per_room_type"][t] for s in summaries]) for t in rooms},
        "runs": len(summaries),
    }


def _fraction(flags: list[bool | None], of: int) -> float | None:
    if of == 0:
        return None
    if any(f is None for f in flags):
        return None
    return sum(bool(f) for f in flags) / of


def failure_breakdown(results: Sequence[EpisodeResult]) -> dict:
    """How the episodes of one run ended, as fractions of all episodes (plus one of failures).

    - ``success``, ``done_not_goal`` (Done at a non-goal state), ``timeout`` (the step limit):
      they sum to 1;
    - ``done_target_out_of_view``: Done at a non-goal state where the target was not
      detected (a subset of ``done_not_goal``);
    - ``looping``: timed out having visited fewer than :data:`LOOP_DISTINCT_STATES` distinct
      states (a subset of ``timeout``);
    - ``failures_target_seen``: the fraction *of the failed episodes* in which the target was
      detected at some visited state (``None`` when nothing failed);
    - ``episodes``: how many.

    A fraction that needs a field some result did not record is ``None``; results without
    an ``outcome`` are a ValueError.
    """
    results = list(results)
    if not results:
        raise ValueError("failure_breakdown needs at least one episode")
    if any(r.outcome is None for r in results):
        raise ValueError("failure_breakdown needs episode results with an outcome (play_episodes records it)")
    n = len(results)
    by = {o: [r for r in results if r.outcome == o] for o in OUTCOMES}
    failed = by["done_not_goal"] + by["timeout"]
    return {
        "success": len(by["success"]) / n,
        "done_not_goal": len(by["done_not_goal"]) / n,
        "done_target_out_of_view": _fraction(
            [None if r.done_in_view is None else not r.done_in_view for r in by["done_not_goal"]], n),
        "timeout": len(by["timeout"]) / n,
        "looping": _fraction([None if r.distinct_states is None else r.distinct_states < LOOP_DISTINCT_STATES
                              for r in by["timeout"]], n),
        "failures_target_seen": _fraction([r.target_seen for r in failed], len(failed)),
        "episodes": n,
    }


def aggregate_failures(breakdowns: Sequence[dict]) -> dict:
    """The mean over runs of each :func:`failure_breakdown` fraction (over the runs where it
    is defined; ``None`` when it is in none), plus ``episodes`` and ``runs``."""
    breakdowns = list(breakdowns)
    if not breakdowns:
        raise ValueError("aggregate_failures needs at least one run")
    out: dict = {}
    for key in FAILURE_KEYS:
        values = [b[key] for b in breakdowns if b[key] is not None]
        out[key] = sum(values) / len(values) if values else None
    out["episodes"] = breakdowns[0]["episodes"]
    out["runs"] = len(breakdowns)
    return out


def format_failures(failures: dict) -> str:
    """One line: how the episodes ended (percent of all episodes; mean over runs)."""
    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}%"

    return (f"Ends: success {pct(failures['success'])}, Done off goal {pct(failures['done_not_goal'])} "
            f"(target not in view {pct(failures['done_target_out_of_view'])}), "
            f"timeout {pct(failures['timeout'])} (looping, < {LOOP_DISTINCT_STATES} states: "
            f"{pct(failures['looping'])}); target seen in {pct(failures['failures_target_seen'])} of failures")


def _cell(mean: float | None, std: float | None, percent: bool) -> str:
    if mean is None:
        return "-"
    if percent:
        return f"{100 * mean:.1f}({100 * (std or 0.0):.1f})"
    return f"{mean:.3f}({(std or 0.0):.3f})"


def format_table(aggregate: dict, title: str | None = None) -> str:
    """The paper's table: rows per room type then overall; ALL: SR, SPL; L_opt>=5: SR, SPL.

    SR in percent with one decimal, SPL with three, the std over runs in parentheses. When
    ``aggregate`` has ``"failures"`` (:func:`aggregate_failures`), a line of
    :func:`format_failures` follows.
    """
    header = ("Room type", "Episodes", "SR", "SPL", "SR", "SPL")
    rows = []
    for name, m in [*aggregate["per_room_type"].items(), ("overall", aggregate["overall"])]:
        rows.append((name, f"{m['episodes']} ({m['episodes_l5']})",
                     _cell(m["sr"], m["sr_std"], True), _cell(m["spl"], m["spl_std"], False),
                     _cell(m["sr_l5"], m["sr_l5_std"], True), _cell(m["spl_l5"], m["spl_l5_std"], False)))
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    all_w = widths[2] + widths[3] + 3
    l5_w = widths[4] + widths[5] + 3
    lead = widths[0] + widths[1] + 3

    def line(cells) -> str:
        left = f"{cells[0]:<{widths[0]}} | {cells[1]:>{widths[1]}}"
        return (f"{left} | {cells[2]:>{widths[2]}}   {cells[3]:>{widths[3]}} | "
                f"{cells[4]:>{widths[4]}}   {cells[5]:>{widths[5]}}")

    rule = "-" * len(line(header))
    out = []
    if title:
        out.append(title)
    runs = aggregate.get("runs", 1)
    out.append(f"{'':<{lead}} | {'ALL':^{all_w}} | {'L_opt>=5':^{l5_w}}")
    out += [line(header), rule]
    out += [line(r) for r in rows[:-1]] + [rule, line(rows[-1])]
    out.append(f"SR in %, SPL in [0, 1]; (std over {runs} run{'s' if runs != 1 else ''}); "
               "Episodes: all (L_opt>=5)")
    if aggregate.get("failures"):
        out.append(format_failures(aggregate["failures"]))
    return "\n".join(out)


def format_comparison(rows: list[tuple[str, dict]], title: str | None = None, extra: str = "") -> str:
    """The paper's method-comparison table (Table 1): one row per method, overall metrics.

    ``rows`` are (method name, aggregate from :func:`aggregate_runs`). Markdown, so it reads
    in a terminal and renders in ``docs/results.md``.
    """
    out = [f"**{title}**", ""] if title else []
    out += ["| Method | Episodes | SR (ALL) | SPL (ALL) | SR (L_opt>=5) | SPL (L_opt>=5) |",
            "|---|---|---|---|---|---|"]
    for name, agg in rows:
        m = agg["overall"]
        out.append(f"| {name} | {m['episodes']} ({m['episodes_l5']}) | {_cell(m['sr'], m['sr_std'], True)} | "
                   f"{_cell(m['spl'], m['spl_std'], False)} | {_cell(m['sr_l5'], m['sr_l5_std'], True)} | "
                   f"{_cell(m['spl_l5'], m['spl_l5_std'], False)} |")
    out.append("")
    out.append("SR in %, SPL in [0, 1], standard deviation over runs in parentheses." + (f" {extra}" if extra else ""))
    return "\n".join(out)
