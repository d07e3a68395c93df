"""``toolkit evaluate``: play a split's fixed episodes with an agent, print the paper's table.

    toolkit evaluate --dataset smoke.h5 --split val --agent expert --json val.json

All episodes of the split run in lockstep over global state ids, with the same transition
rule as the environment (:func:`toolkit.env.step_states`), so a neural agent runs one batched
forward pass per step. Run r (of ``--runs R``) uses seed ``S + r``; a deterministic agent
gives R identical runs. :func:`evaluate_agent` is the same evaluation as a function, for
periodic validation inside training loops.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from toolkit.constants import SPLITS, max_episode_steps
from toolkit.errors import CrgnavError
from toolkit.metrics import EpisodeResult, aggregate_runs, format_table, summarize


def _dataset(dataset, split: str):
    from toolkit.offline.dataset import OfflineDataset, open_dataset

    if split not in SPLITS:
        raise CrgnavError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    if not isinstance(dataset, OfflineDataset):
        dataset = open_dataset(dataset, splits=(split,), load_observations=True)
    return dataset


def split_episodes(dataset, split: str, limit: int | None = None) -> np.ndarray:
    """The split's fixed episodes (E, 4): scene index, start (global id), target, L_opt."""
    episodes = dataset.episodes.get(split)
    if episodes is None or len(episodes) == 0:
        raise CrgnavError(f"{dataset.path} has no {split} episodes")
    if limit is not None:
        if limit < 1:
            raise CrgnavError("--episodes-limit must be at least 1")
        episodes = episodes[:limit]
    if (episodes[:, 3] < 1).any():
        raise CrgnavError(f"{dataset.path} has {split} episodes with an unreachable target")
    return episodes


def play_episodes(dataset, split: str, agent, seed: int, episodes: np.ndarray,
                  progress=None) -> list[EpisodeResult]:
    """Play ``episodes`` (rows of :func:`split_episodes`) in lockstep; one result per row."""
    from toolkit.env import step_states

    scenes = episodes[:, 0]
    states = episodes[:, 1].astype(np.int64).copy()
    targets = episodes[:, 2].astype(np.int64)
    n = len(episodes)
    max_steps = np.array([max_episode_steps(split, dataset.scenes[s].room_type) for s in scenes])
    length = np.zeros(n, np.int64)
    success = np.zeros(n, bool)
    running = np.ones(n, bool)
    prev = np.full(n, -1, np.int64)
    history = [[int(s)] for s in states]
    agent.reset(targets, seed)
    while running.any():
        rows = np.flatnonzero(running)
        actions = np.asarray(agent.act(rows, states[rows], targets[rows], prev[rows], history),
                             dtype=np.int64).reshape(-1)
        if actions.shape != rows.shape:
            raise ValueError(f"agent returned {actions.shape[0]} actions for {len(rows)} episodes")
        nxt, done, succ = step_states(dataset, states[rows], actions, targets[rows])
        states[rows] = nxt
        length[rows] += 1
        success[rows] = succ
        prev[rows] = actions
        for r, s in zip(rows[~done].tolist(), nxt[~done].tolist()):
            history[r].append(s)
        ended = rows[done | (length[rows] >= max_steps[rows])]
        running[ended] = False
        if progress is not None and len(ended):
            progress.update(len(ended))
    return [
        EpisodeResult(success=bool(success[i]), length=int(length[i]), l_opt=int(episodes[i, 3]),
                      room_type=dataset.scenes[scenes[i]].room_type,
                      scene=dataset.scenes[scenes[i]].scene_id, target=int(targets[i]),
                      start=int(episodes[i, 1]))
        for i in range(n)
    ]


def evaluate_agent(dataset, split: str, agent, runs: int = 1, seed: int = 0,
                   episodes_limit: int | None = None, progress: bool = False) -> dict:
    """Mean and std over ``runs`` of every metric on the split's fixed episodes.

    ``dataset``: a path or an :class:`OfflineDataset`; ``agent``: an agent object or a
    :func:`toolkit.agents.load_agent` spec. Returns :func:`toolkit.metrics.aggregate_runs`'s
    dict plus ``"per_run"`` (each run's overall metrics).
    """
    from toolkit.agents import load_agent

    if runs < 1:
        raise CrgnavError("--runs must be at least 1")
    dataset = _dataset(dataset, split)
    episodes = split_episodes(dataset, split, episodes_limit)
    if isinstance(agent, str):
        agent = load_agent(agent, dataset, seed)
    from tqdm.auto import tqdm

    summaries = []
    with tqdm(total=runs * len(episodes), unit="episode", desc=f"evaluate {split}",
              disable=None if progress else True, leave=False) as bar:
        for r in range(runs):
            summaries.append(summarize(play_episodes(dataset, split, agent, seed + r, episodes, bar)))
    out = aggregate_runs(summaries)
    out["per_run"] = [s["overall"] for s in summaries]
    return out


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="dataset file (HDF5)")
    parser.add_argument("--split", default="val", help="val or test (default val); train has no fixed episodes")
    parser.add_argument("--agent", required=True, help="'random', 'expert' or a checkpoint file")
    parser.add_argument("--runs", type=int, default=1, help="repeat R times with seeds S..S+R-1 (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the results as JSON (atomic)")
    parser.add_argument("--episodes-limit", type=int, default=None, metavar="K",
                        help="only the first K episodes of the split (a quick look)")


def run(args: argparse.Namespace) -> int:
    from toolkit.io import ensure_writable_dir, write_json

    if args.json:
        ensure_writable_dir(Path(args.json))  # fail before the evaluation, not after
    dataset = _dataset(args.dataset, args.split)
    split_episodes(dataset, args.split, args.episodes_limit)
    from toolkit.agents import load_agent

    agent = load_agent(args.agent, dataset, args.seed)
    result = evaluate_agent(dataset, args.split, agent, runs=args.runs, seed=args.seed,
                            episodes_limit=args.episodes_limit, progress=True)
    title = f"{args.agent} on {args.dataset} [{args.split}], {args.runs} run(s), seed {args.seed}"
    print(format_table(result, title=title))
    if args.json:
        payload = {
            "overall": result["overall"],
            "per_room_type": result["per_room_type"],
            "runs": result["runs"],
            "agent": args.agent,
            "dataset": str(args.dataset),
            "dataset_fingerprint": dataset.fingerprint,
            "split": args.split,
            "seed": args.seed,
            "episodes_limit": args.episodes_limit,
            "per_run": result["per_run"],
        }
        write_json(args.json, payload)
        print(f"wrote {args.json}")
    return 0
