"""How many test episodes a paired comparison needs: the 95 % interval of B - A against the
number of episodes per room and of rooms, and the episodes per room for a target width.

    python experiments/eval_size.py runs/experiments/seed0/eval/bc-full.json \
        runs/experiments/seed0/eval/a3c-full.json --target 3

The two arguments are ``toolkit compare``'s groups (a ``toolkit evaluate --json`` file, or
several separated by commas: training seeds of one method), scored on the same episodes.
The script measures the half-width of the paired difference's 95 % interval (the
hierarchical bootstrap of :mod:`toolkit.stats`) on subsamples of the episodes:

1. every room, ``m`` of its episodes (drawn without replacement), for a grid of ``m`` up to
   the smallest room's count;
2. ``k`` of the rooms (drawn without replacement), all their episodes, for ``k`` = 2 ... N;

each point the mean over ``--subsets`` draws (``--resamples`` each; the point of all episodes
is computed once, with 10,000). Then it extrapolates with the 1/sqrt(n) law:
the squared half-width is fitted as ``a + b / m`` over the first curve (least squares), so
that ``b / m`` is the part that shrinks as 1 / sqrt(episodes per room) and ``a`` the part
only more rooms remove; the second curve checks the 1/sqrt(rooms) law, ``h(k)^2 = c / k``.
It prints both curves beside their fits, and the episodes per room that bring the
half-width to ``--target`` points at the present rooms, or, where ``a`` alone exceeds the
target, the rooms needed instead. Points are 100 x the metric (SR: percentage points).
These are extrapolations of the law from the subsamples, not measurements.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from toolkit.compare import COMPARED, load_groups
from toolkit.errors import CrgnavError, report_errors
from toolkit.io import check_output_file, write_json
from toolkit.stats import RESAMPLES, paired_difference


def half_width(a: np.ndarray, b: np.ndarray, rooms: np.ndarray, resamples: int, seed: int) -> float:
    """Half the width of the paired difference's 95 % interval (b - a), in the metric's units."""
    c = paired_difference(a, b, rooms, resamples=resamples, seed=seed)
    return (c.high - c.low) / 2


def episode_grid(smallest: int) -> list[int]:
    """Episodes per room to measure: fractions of the smallest room's count, at least 2."""
    grid = {max(2, round(smallest * f)) for f in (1 / 8, 1 / 4, 3 / 8, 1 / 2, 3 / 4, 1)}
    return sorted(m for m in grid if m <= smallest)


def room_grid(rooms: int) -> list[int]:
    """Numbers of rooms to measure: 2 ... N (at most 8 values, evenly spread)."""
    if rooms < 2:
        return [rooms]
    return sorted({int(round(k)) for k in np.linspace(2, rooms, min(rooms - 1, 8))})


def measure(a: np.ndarray, b: np.ndarray, rooms: np.ndarray, subsets: int, resamples: int,
            seed: int) -> tuple[list[dict], list[dict]]:
    """The two curves of the module docstring: rows of (episodes per room, rooms, episodes,
    half-width)."""
    rng = np.random.default_rng(seed)
    labels = np.unique(rooms)
    members = [np.flatnonzero(rooms == r) for r in labels]
    sizes = np.array([len(m) for m in members])
    calls = iter(range(seed, seed + 10**9))

    # every episode: one value for both curves, with more resamples (it anchors the laws)
    full = half_width(a, b, rooms, max(resamples, RESAMPLES), next(calls))

    def point(idx_sets: list[np.ndarray]) -> float:
        if len(idx_sets) == 1 and len(idx_sets[0]) == len(rooms):
            return full
        return float(np.mean([half_width(a[:, i], b[:, i], rooms[i], resamples, next(calls)) for i in idx_sets]))

    by_episodes = []
    for m in episode_grid(int(sizes.min())):
        draws = 1 if (sizes == m).all() else subsets
        idx = [np.concatenate([rng.choice(ix, m, replace=False) for ix in members]) for _ in range(draws)]
        by_episodes.append({"episodes_per_room": m, "rooms": len(labels), "episodes": m * len(labels),
                            "half_width": point(idx)})
    by_rooms = []
    for k in room_grid(len(labels)):
        draws = 1 if k == len(labels) else subsets
        idx = [np.concatenate([members[j] for j in sorted(rng.choice(len(labels), k, replace=False))])
               for _ in range(draws)]
        by_rooms.append({"rooms": k, "episodes": round(float(np.mean([len(i) for i in idx]))),
                         "half_width": point(idx)})
    return by_episodes, by_rooms


def fit_episodes(rows: list[dict]) -> tuple[float, float]:
    """(a, b) of ``half_width^2 = a + b / m`` through the last row (all episodes per room),
    fitted to the others by least squares on relative errors; ``0 <= a <= half_width^2``."""
    m = np.array([r["episodes_per_room"] for r in rows], np.float64)
    y = np.array([r["half_width"] ** 2 for r in rows])
    full_m, full_y = m[-1], y[-1]
    u, v = 1 - full_m / m, full_y * full_m / m  # the curve through the last row: a * u + v
    w = 1 / np.maximum(y, 1e-300) ** 2
    a = float(np.sum(w * u * (y - v)) / np.sum(w * u * u)) if np.any(u != 0) else 0.0
    a = min(max(a, 0.0), float(full_y))
    return a, float((full_y - a) * full_m)


def plan(now: float, a: float, b: float, rooms: int, per_room: int, target: float) -> dict:
    """What a half-width of ``target`` takes, from the present half-width ``now`` at ``rooms``
    rooms of ``per_room`` episodes: episodes per room by the 1/sqrt(n) law; the same with the
    fit's rooms' part ``a`` held fixed (None: ``a`` alone is wider than the target); rooms at
    ``per_room`` episodes each by the 1/sqrt(rooms) law."""
    with_rooms = None if a >= target**2 else (math.ceil(b / (target**2 - a)) if b > 0 else 1)
    return {"target": target, "half_width": now, "rooms": rooms, "present_episodes_per_room": per_room,
            "episodes_per_room": math.ceil(per_room * (now / target) ** 2),
            "room_part": math.sqrt(a), "episodes_per_room_with_room_part": with_rooms,
            "rooms_at_present_episodes": math.ceil(rooms * (now / target) ** 2)}


def report(metric: str, by_episodes: list[dict], by_rooms: list[dict], fit: tuple[float, float], result: dict,
           files: list[str]) -> str:
    """The two curves beside the laws, and the plan, as markdown."""
    a, b = fit
    now, rooms, per_room = result["half_width"], result["rooms"], result["present_episodes_per_room"]

    def pts(v: float) -> str:
        return f"{100 * v:.2f}"

    label = COMPARED[metric][0]
    out = [f"Half-width of the 95% interval of the paired {label} difference B - A, in points "
           f"(A: {files[0]}; B: {files[1]})", "",
           "| Episodes per room | Rooms | Episodes | Half-width | 1/sqrt(n) law | Fit a + b/m |",
           "|---|---|---|---|---|---|"]
    for r in by_episodes:
        m = r["episodes_per_room"]
        out.append(f"| {m} | {r['rooms']} | {r['episodes']} | {pts(r['half_width'])} | "
                   f"{pts(now * math.sqrt(per_room / m))} | {pts(math.sqrt(a + b / m))} |")
    out += ["", "| Rooms | Episodes | Half-width | 1/sqrt(rooms) law |", "|---|---|---|---|"]
    for r in by_rooms:
        out.append(f"| {r['rooms']} | {r['episodes']} | {pts(r['half_width'])} | "
                   f"{pts(now * math.sqrt(rooms / r['rooms']))} |")
    t = 100 * result["target"]
    with_rooms = result["episodes_per_room_with_room_part"]
    out += ["",
            f"Episodes per room for +/- {t:g} {label} points at {rooms} rooms, extrapolated by the 1/sqrt(n) "
            f"law from the present +/- {pts(now)} at {per_room}: {result['episodes_per_room']}.",
            f"The fit half-width^2 = a + b/m puts a = ({pts(result['room_part'])} points)^2 in the rooms, which "
            f"more episodes per room do not remove (estimated from {rooms} rooms, so itself uncertain); with it: "
            + (f"{with_rooms} episodes per room." if with_rooms is not None else f"not reachable at {rooms} rooms.")
            + f" By the 1/sqrt(rooms) law, rooms needed at {per_room} episodes each: "
              f"{result['rooms_at_present_episodes']}.",
            "These are extrapolations of the laws from the subsamples above, not measurements."]
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    if args.json:
        check_output_file(args.json, "--json")
    if len(args.groups) != 2:
        raise CrgnavError(f"give two groups of result files, A and B (got {len(args.groups)})")
    paired = load_groups(args.groups)
    a, b = (g.values(args.metric) for g in paired.groups)
    by_episodes, by_rooms = measure(a, b, paired.rooms, args.subsets, args.resamples, args.seed)
    now = by_rooms[-1]["half_width"]  # all rooms, all episodes
    if now == 0:
        raise CrgnavError("the interval of B - A has no width on these episodes (the same difference on every "
                          "resample): nothing to extrapolate")
    fit = fit_episodes(by_episodes)
    result = plan(now, *fit, paired.num_rooms, round(paired.episodes / paired.num_rooms), args.target / 100)
    files = [",".join(f.path for f in g.files) for g in paired.groups]
    print(report(args.metric, by_episodes, by_rooms, fit, result, files))
    if args.json:
        write_json(args.json, {"metric": args.metric, "groups": files, "split": paired.split,
                               "dataset_fingerprint": paired.fingerprint, "by_episodes_per_room": by_episodes,
                               "by_rooms": by_rooms, "fit": {"a": fit[0], "b": fit[1]}, "plan": result,
                               "subsets": args.subsets, "resamples": args.resamples, "seed": args.seed})
        print(f"wrote {args.json}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("groups", nargs="+", metavar="RESULTS",
                   help="two groups: A.json[,A2.json,...] B.json[,B2.json,...] (toolkit evaluate --json files)")
    p.add_argument("--metric", default="sr", choices=list(COMPARED))
    p.add_argument("--target", type=float, default=3.0,
                   help="the half-width wanted, in points (100 x the metric; default 3)")
    p.add_argument("--subsets", type=int, default=10, help="subsamples per point (default 10)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples per subsample (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the curves and the plan as JSON")
    args = p.parse_args(argv)
    if not args.target > 0 or not math.isfinite(args.target):
        p.error("--target must be a positive number of points")
    if args.subsets < 1 or args.resamples < 100:
        p.error("--subsets must be at least 1 and --resamples at least 100")
    return report_errors(f"experiments/{Path(__file__).name}", lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
