"""SR, SPL and their L_opt >= 5 subset, per room type, per L_opt bucket and overall; the
field's other metrics (distance to success, SoftSPL); mean and std over runs.

The paper's Section 4.2: ``SR = mean(S_n)`` and ``SPL = mean(S_n * L_opt / max(L_n, L_opt))``,
where ``L_n`` counts the actions of episode n *including Done* and ``L_opt`` is
``distance[start, target]`` (also counting Done). The "L_opt >= 5" columns repeat SR and SPL
on the episodes with ``L_opt >= constants.LONG_EPISODE_L_OPT`` only; ``per_l_opt`` repeats
them per bucket of :data:`L_OPT_BUCKETS`.

Distance to success at the episode's end (:func:`distance_to_success`): ``dts`` in graph
steps, ``distance[final_state, target] - 1``, the optimal actions left excluding Done (0 at
a goal state, so 0 on success); ``dts_m`` in metres, the Euclidean (x, z) distance from the
final position to the nearest position of a success state of that target in the room.
SoftSPL (:func:`soft_spl`, Habitat's, on graph steps) credits progress towards the goal.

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

import numpy as np

from toolkit.constants import LONG_EPISODE_L_OPT, ROOM_TYPES

METRICS = ("sr", "spl", "sr_l5", "spl_l5")
# SoftSPL and the distance to success at the end (steps, metres): means over episodes
EXTRA_METRICS = ("soft_spl", "dts", "dts_m")
# Lower edges of the L_opt buckets of ``per_l_opt``: 1-4, 5-9, 10+ (the second starts at
# the paper's LONG_EPISODE_L_OPT)
L_OPT_BUCKETS = (1, LONG_EPISODE_L_OPT, 10)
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

    The distance fields (``None``: not recorded): ``dts`` the optimal actions left at the
    end, excluding Done (``None`` too where the target cannot be reached from the final
    state), ``dts_m`` the metres to the nearest success position, ``soft_spl``
    (:func:`soft_spl`).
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
    dts: int | None = None
    dts_m: float | None = None
    soft_spl: float | None = None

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


def spl_values(success, length, l_opt) -> np.ndarray:
    """:func:`spl` of many episodes at once (arrays of the same shape)."""
    success, length, l_opt = (np.asarray(v) for v in (success, length, l_opt))
    if (l_opt < 1).any():
        raise ValueError("l_opt must be at least 1")
    return success.astype(np.float64) * l_opt / np.maximum(length, l_opt)


def soft_spl(dts, length, l_opt):
    """SoftSPL (Habitat's definition, on graph steps): ``progress * L_opt / max(L, L_opt)``.

    ``progress = clip(1 - d_T / d_0, 0, 1)`` with ``d_T = dts`` the distance to success at
    the end and ``d_0 = L_opt - 1`` the one at the start, both in graph steps excluding Done
    (``d_0`` is taken as at least 1); ``L`` and ``L_opt`` count actions including Done, as in
    :func:`spl`. It equals SPL on a success (``d_T = 0``), is 0 for an episode that ends no
    closer than it started, and is in [0, 1]. Scalars or arrays; ``dts`` -1 means the target
    cannot be reached from the final state (progress 0).
    """
    dts, length, l_opt = (np.asarray(v, dtype=np.float64) for v in (dts, length, l_opt))
    if (l_opt < 1).any():
        raise ValueError("l_opt must be at least 1")
    progress = np.where(dts < 0, 0.0, np.clip(1 - dts / np.maximum(l_opt - 1, 1), 0.0, 1.0))
    out = progress * l_opt / np.maximum(length, l_opt)
    return float(out) if out.ndim == 0 else out


def distance_to_success(dataset, final_states, targets) -> tuple[np.ndarray, np.ndarray]:
    """(dts, dts_m) of episodes that ended at global ``final_states`` looking for ``targets``.

    ``dts`` (int64): ``dataset.distance[final, target] - 1``, the optimal actions left
    excluding Done (0 at a goal state), -1 where the target cannot be reached; ``dts_m``
    (float64): the Euclidean distance in metres from the final (x, z) to the nearest (x, z)
    of a success state of that target in the final state's room (``dataset.goal``), inf
    where the room has none. One vectorised pass per (room, target) pair, none per episode.
    """
    final_states = np.asarray(final_states, dtype=np.int64)
    targets = np.asarray(targets, dtype=np.int64)
    steps = dataset.distance[final_states, targets].astype(np.int64)
    dts = np.where(steps > 0, steps - 1, -1)
    where = dataset.states[final_states, :2].astype(np.float64)  # (E, 2) x, z in metres
    rooms = np.asarray(dataset.scene_of_state)[final_states].astype(np.int64)
    dts_m = np.full(len(final_states), np.inf)
    pairs, inverse = np.unique(np.stack([rooms, targets], axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    for p, (room, target) in enumerate(pairs):
        scene = dataset.scenes[int(room)]
        goals = scene.offset + np.flatnonzero(dataset.goal[scene.offset : scene.stop, int(target)])
        if len(goals) == 0:
            continue
        spots = np.unique(dataset.states[goals, :2].astype(np.float64), axis=0)  # (G, 2)
        rows = np.flatnonzero(inverse == p)
        gaps = where[rows, None, :] - spots[None, :, :]  # (n, G, 2)
        dts_m[rows] = np.sqrt((gaps ** 2).sum(axis=-1)).min(axis=1)
    return dts, dts_m


def _rates(results: Sequence[EpisodeResult]) -> tuple[float | None, float | None]:
    if not results:
        return None, None
    sr = sum(bool(r.success) for r in results) / len(results)
    return sr, sum(spl(r.success, r.length, r.l_opt) for r in results) / len(results)


def _mean_of(values: list[float | None]) -> float | None:
    """The mean over the recorded values (``None``: not recorded); ``None`` if none are."""
    known = [v for v in values if v is not None]
    return sum(known) / len(known) if known else None


def _summary(results: Sequence[EpisodeResult]) -> dict:
    long = [r for r in results if r.l_opt >= LONG_EPISODE_L_OPT]
    sr, spl_ = _rates(results)
    sr_l5, spl_l5 = _rates(long)
    return {"sr": sr, "spl": spl_, "sr_l5": sr_l5, "spl_l5": spl_l5,
            "soft_spl": _mean_of([r.soft_spl for r in results]), "dts": _mean_of([r.dts for r in results]),
            "dts_m": _mean_of([r.dts_m for r in results]),
            "episodes": len(results), "episodes_l5": len(long)}


def bucket_label(index: int) -> str:
    """The name of :data:`L_OPT_BUCKETS` bucket ``index``: ``"1-4"``, ``"5-9"``, ``"10+"``."""
    lo = L_OPT_BUCKETS[index]
    if index + 1 == len(L_OPT_BUCKETS):
        return f"{lo}+"
    return f"{lo}-{L_OPT_BUCKETS[index + 1] - 1}"


def l_opt_bucket(l_opt: int) -> str:
    """The label of the :data:`L_OPT_BUCKETS` bucket holding ``l_opt``."""
    index = int(np.searchsorted(L_OPT_BUCKETS, l_opt, side="right")) - 1
    if index < 0:
        raise ValueError(f"l_opt must be at least {L_OPT_BUCKETS[0]} (got {l_opt})")
    return bucket_label(index)


def _room_order(names: Iterable[str]) -> list[str]:
    names = set(names)
    known = [r for r in ROOM_TYPES if r in names]
    return known + sorted(names - set(known))


def summarize(results: Sequence[EpisodeResult]) -> dict:
    """``{"overall": {...}, "per_room_type": {type: {...}}, "per_l_opt": {bucket: {...}}}``
    for one run (every bucket of :data:`L_OPT_BUCKETS`, empty ones included).

    Each metrics object: sr, spl, sr_l5, spl_l5 (fractions in [0, 1], ``None`` on an empty
    subset), soft_spl, dts, dts_m (means over the episodes that recorded them, ``None`` when
    none did), episodes, episodes_l5.
    """
    results = list(results)
    rooms = _room_order(r.room_type for r in results)
    buckets = [l_opt_bucket(r.l_opt) for r in results]
    return {
        "overall": _summary(results),
        "per_room_type": {t: _summary([r for r in results if r.room_type == t]) for t in rooms},
        "per_l_opt": {b: _summary([r for r, rb in zip(results, buckets) if rb == b])
                      for b in map(bucket_label, range(len(L_OPT_BUCKETS)))},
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
    for m in METRICS + EXTRA_METRICS:
        if m in METRICS or all(m in o for o in objs):
            out[m], out[f"{m}_std"] = _mean_std([o[m] for o in objs])
    out["episodes"] = objs[0]["episodes"]
    out["episodes_l5"] = objs[0]["episodes_l5"]
    return out


def aggregate_runs(summaries: Sequence[dict]) -> dict:
    """Mean and sample std (``<metric>_std``) of every metric over runs of the same episodes.

    Returns ``{"overall": {...}, "per_room_type": {...}, "runs": R}``, and ``"per_l_opt"``
    when every summary has it.
    """
    summaries = list(summaries)
    if not summaries:
        raise ValueError("aggregate_runs needs at least one run")
    rooms = _room_order(t for s in summaries for t in s["per_room_type"])
    out = {
        "overall": _aggregate([s["overall"] for s in summaries]),
        "per_room_type": {t: _aggregate([s["per_room_type"][t] for s in summaries]) for t in rooms},
        "runs": len(summaries),
    }
    if all("per_l_opt" in s for s in summaries):
        buckets = list(summaries[0]["per_l_opt"])
        out["per_l_opt"] = {b: _aggregate([s["per_l_opt"][b] for s in summaries]) for b in buckets}
    return out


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


def _cell(mean: float | None, std: float | None, percent: bool, single: bool = False, digits: int = 3) -> str:
    """``mean(std)``; ``mean(-)`` for one run, which has no spread; ``-`` without a value."""
    if mean is None:
        return "-"
    if percent:
        return f"{100 * mean:.1f}({'-' if single else f'{100 * (std or 0.0):.1f}'})"
    return f"{mean:.{digits}f}({'-' if single else f'{(std or 0.0):.{digits}f}'})"


def _grid(header: tuple[str, ...], rows: list[tuple[str, ...]], groups: list[tuple[str, int]]) -> list[str]:
    """A text table: the first two columns (name, episodes), then column ``groups`` of
    (title, number of columns) separated by ``|``; a rule before the last row."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells) -> str:
        out, col = f"{cells[0]:<{widths[0]}} | {cells[1]:>{widths[1]}}", 2
        for _, n in groups:
            out += " | " + "   ".join(f"{cells[c]:>{widths[c]}}" for c in range(col, col + n))
            col += n
        return out

    lead, col, titles = widths[0] + widths[1] + 3, 2, []
    for title, n in groups:
        titles.append(f"{title:^{sum(widths[col : col + n]) + 3 * (n - 1)}}")
        col += n
    rule = "-" * len(line(header))
    return ([f"{'':<{lead}} | " + " | ".join(titles), line(header), rule]
            + [line(r) for r in rows[:-1]] + [rule, line(rows[-1])])


def format_intervals(intervals: dict) -> str:
    """One line: the bootstrap intervals of SR and SPL (``evaluate_agent``'s ``"intervals"``)."""
    sr, spl_ = intervals["sr"], intervals["spl"]
    return (f"{100 * intervals['level']:.0f}% interval (bootstrap over the {intervals['rooms']} room(s), "
            f"then their episodes; {intervals['resamples']:,} resamples): "
            f"SR [{100 * sr['low']:.1f}, {100 * sr['high']:.1f}], SPL [{spl_['low']:.3f}, {spl_['high']:.3f}]")


def format_l_opt_table(aggregate: dict) -> str:
    """SR, SPL, SoftSPL and the distance to success at the end per L_opt bucket and overall."""
    single = aggregate.get("runs", 1) == 1
    header = ("L_opt", "Episodes", "SR", "SPL", "SoftSPL", "steps", "m")
    rows = []
    for name, m in [*aggregate["per_l_opt"].items(), ("overall", aggregate["overall"])]:
        rows.append((name, str(m["episodes"]), _cell(m["sr"], m["sr_std"], True, single),
                     _cell(m["spl"], m["spl_std"], False, single),
                     _cell(m.get("soft_spl"), m.get("soft_spl_std"), False, single),
                     _cell(m.get("dts"), m.get("dts_std"), False, single, 2),
                     _cell(m.get("dts_m"), m.get("dts_m_std"), False, single, 2)))
    out = _grid(header, rows, [("ALL", 3), ("distance to success", 2)])
    out.append("By L_opt bucket; distance to success at the end: optimal actions left (steps), metres to "
               "the nearest success position (m)")
    return "\n".join(out)


def format_table(aggregate: dict, title: str | None = None) -> str:
    """The paper's table: rows per room type then overall; ALL: SR, SPL; L_opt>=5: SR, SPL.

    SR in percent with one decimal, SPL with three, the std over runs in parentheses (``-``
    for a single run). When ``aggregate`` has them, these follow: the line of
    :func:`format_intervals` (``"intervals"``), the table of :func:`format_l_opt_table`
    (``"per_l_opt"``), and last the line of :func:`format_failures` (``"failures"``,
    :func:`aggregate_failures`).
    """
    runs = aggregate.get("runs", 1)
    single = runs == 1
    header = ("Room type", "Episodes", "SR", "SPL", "SR", "SPL")
    rows = []
    for name, m in [*aggregate["per_room_type"].items(), ("overall", aggregate["overall"])]:
        rows.append((name, f"{m['episodes']} ({m['episodes_l5']})",
                     _cell(m["sr"], m["sr_std"], True, single), _cell(m["spl"], m["spl_std"], False, single),
                     _cell(m["sr_l5"], m["sr_l5_std"], True, single),
                     _cell(m["spl_l5"], m["spl_l5_std"], False, single)))
    out = [title] if title else []
    out += _grid(header, rows, [("ALL", 2), ("L_opt>=5", 2)])
    out.append(f"SR in %, SPL in [0, 1]; (std over {runs} run{'s' if runs != 1 else ''}); "
               "Episodes: all (L_opt>=5)")
    if aggregate.get("intervals"):
        out.append(format_intervals(aggregate["intervals"]))
    if aggregate.get("per_l_opt"):
        out.append(format_l_opt_table(aggregate))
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
        m, single = agg["overall"], agg.get("runs", 1) == 1
        out.append(f"| {name} | {m['episodes']} ({m['episodes_l5']}) | {_cell(m['sr'], m['sr_std'], True, single)} | "
                   f"{_cell(m['spl'], m['spl_std'], False, single)} | "
                   f"{_cell(m['sr_l5'], m['sr_l5_std'], True, single)} | "
                   f"{_cell(m['spl_l5'], m['spl_l5_std'], False, single)} |")
    out.append("")
    single = any(agg.get("runs", 1) == 1 for _, agg in rows)
    out.append("SR in %, SPL in [0, 1], standard deviation over runs in parentheses"
               + (" (- for a single run)." if single else ".") + (f" {extra}" if extra else ""))
    return "\n".join(out)
