"""Pretraining samples: expert (Dijkstra) or random-walk trajectories, labelled by the expert.

A sample is ``(window, target, label)``: the global state ids of the last L frames of an
episode (left-padded with -1 before the episode start, the convention of
:func:`toolkit.models.inputs.window_ids`), the target category and the expert's optimal
action at the window's last state (:func:`toolkit.offline.expert.optimal_actions`: the
lowest-index movement action that decreases ``distance`` by one, Done at a goal state).
Samples are three compact int arrays; observations are gathered from the dataset's
in-memory arrays at batch time (:func:`toolkit.models.inputs.gather`).

Episodes are drawn as ``OfflineNavEnv.reset`` draws them: a scene of the split uniformly, a
target uniformly among those with a goal in the scene, a start uniformly among the
horizon-0 non-goal states from which the target is reachable; from a seeded numpy Generator,
so the samples are a function of (dataset, split, count, seed, kind) and a resumed run
regenerates them instead of storing them.

Trajectory kinds:
- ``expert``: follow the optimal action until Done; the Done step is a sample too. An episode
  of L_opt gives L_opt samples.
- ``random``: uniform over the five *movement* actions (a random Done would end most walks
  after a handful of steps); the walk ends when it stands on a goal state (that state's
  sample is labelled Done) or after ``TRAIN_MAX_STEPS`` (50) samples, like a training episode
  of the environment. A walk that enters a state from which the target cannot be reached (a
  one-way move) ends before that state: it has no optimal action to learn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.constants import DONE, NUM_MOVEMENT_ACTIONS, TRAIN_MAX_STEPS
from toolkit.errors import CrgnavError
from toolkit.offline.expert import optimal_actions

TRAJECTORY_KINDS: tuple[str, ...] = ("expert", "random")


@dataclass(frozen=True)
class Samples:
    """M samples. ``episode`` (M,) numbers the trajectory each sample comes from."""

    windows: np.ndarray  # (M, L) int64 global state ids, -1 = before the episode start
    targets: np.ndarray  # (M,) int64 target category
    labels: np.ndarray  # (M,) int64 optimal action
    episode: np.ndarray  # (M,) int64 trajectory index

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def states(self) -> np.ndarray:
        """(M,) the current (last) state of every window."""
        return self.windows[:, -1]

    def digest(self) -> str:
        """A short hash of the arrays: a resumed run checks it regenerated the same samples."""
        import hashlib

        h = hashlib.sha1()
        for a in (self.windows, self.targets, self.labels):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]


def sample_episodes(dataset, split: str, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) int64 rows (scene index, start global id, target), each drawn as the env
    draws an episode (:func:`toolkit.env.sample_episode`)."""
    from toolkit.env import sample_episode

    pool = dataset.start_pool(split)
    if not pool:
        raise CrgnavError(f"{dataset.path}: no {split} scene has a reachable target")
    return np.array([sample_episode(pool, rng) for _ in range(count)], np.int64).reshape(count, 3)


def _rollout(dataset, episodes: np.ndarray, kind: str, rng: np.random.Generator):
    """Lockstep over all episodes; returns per-sample (episode, state, label), step-major."""
    states = episodes[:, 1].copy()
    targets = episodes[:, 2]
    running = np.ones(len(episodes), bool)
    ep_parts, state_parts, label_parts = [], [], []
    max_steps = TRAIN_MAX_STEPS if kind == "random" else None
    step = 0
    while running.any():
        rows = np.flatnonzero(running)
        if kind == "random":  # a walk ends before a state with no path to the target
            reachable = dataset.distance[states[rows], targets[rows]] >= 1
            running[rows[~reachable]] = False
            rows = rows[reachable]
            if not len(rows):
                break
        labels = optimal_actions(dataset, states[rows], targets[rows])  # (b,)
        ep_parts.append(rows)
        state_parts.append(states[rows].copy())
        label_parts.append(labels)
        at_goal = labels == DONE  # Done: the trajectory ends with this sample
        if kind == "expert":
            moves = labels
        else:
            moves = rng.integers(0, NUM_MOVEMENT_ACTIONS, size=len(rows))
        moving = rows[~at_goal]
        states[moving] = dataset.transitions[states[moving], moves[~at_goal]]
        running[rows[at_goal]] = False
        step += 1
        if max_steps is not None and step >= max_steps:
            break
    return np.concatenate(ep_parts), np.concatenate(state_parts), np.concatenate(label_parts)


def windows_from_paths(episode: np.ndarray, states: np.ndarray, length: int) -> np.ndarray:
    """(M, L) windows for samples sorted by (episode, step): the last ``length`` states of
    each sample's own episode, left-padded with -1 (vectorized ``window_ids``)."""
    m = len(states)
    pos = np.arange(m)
    first = np.r_[0, np.flatnonzero(np.diff(episode)) + 1]  # first sample of each trajectory
    start = np.repeat(first, np.diff(np.r_[first, m]))  # (M,) position of own episode start
    idx = pos[:, None] - (length - 1) + np.arange(length)  # (M, L)
    valid = idx >= start[:, None]
    return np.where(valid, states[np.maximum(idx, 0)], -1).astype(np.int64)


def make_samples(dataset, split: str, count: int, seq_len: int, seed: int | list[int],
                 kind: str = "expert") -> Samples:
    """Samples of ``count`` trajectories of ``kind`` in the scenes of ``split``."""
    if kind not in TRAJECTORY_KINDS:
        raise CrgnavError(f"unknown trajectory kind {kind!r}; choose from {', '.join(TRAJECTORY_KINDS)}")
    if count < 1:
        raise CrgnavError(f"the number of {split} episodes must be at least 1, got {count}")
    if not dataset.scene_indices(split):
        raise CrgnavError(f"{dataset.path} has no {split} scenes")
    rng = np.random.default_rng(seed)
    episodes = sample_episodes(dataset, split, count, rng)
    ep, states, labels = _rollout(dataset, episodes, kind, rng)
    order = np.argsort(ep, kind="stable")  # step-major -> episode-major, steps in order
    ep, states, labels = ep[order], states[order], labels[order]
    return Samples(windows=windows_from_paths(ep, states, seq_len), targets=episodes[ep, 2].copy(),
                   labels=labels.astype(np.int64), episode=ep.astype(np.int64))
