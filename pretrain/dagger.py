"""DAgger's data: states the current policy visits, labelled with the expert's action.

Behaviour cloning on expert trajectories only ever sees states on optimal paths; the agent
that acts on its own drifts off them and has never been taught what to do there (loops,
blocked moves, Done in the wrong place). DAgger (Ross et al., 2011) rolls out the current
policy, labels every state it visits with the expert's action, adds those samples to the
training set and retrains. The offline graph gives the expert's action at every state for
free (:func:`toolkit.offline.expert.optimal_actions`).

A round's episodes are drawn like pretraining's (:func:`pretrain.trajectories.sample_episodes`,
train scenes only) and played in lockstep with the environment's rule
(:func:`toolkit.env.step_states`): at each step every episode takes the expert's action with
probability ``beta`` and the policy's otherwise (sampled or greedy, as it will act when
scored). An episode ends with Done (whoever chose it), after ``TRAIN_MAX_STEPS`` steps, or
before a state from which the target cannot be reached (a one-way move: no label exists).
Windows are the last L states of the episode's own history, repeats after blocked moves
included, exactly as the evaluator builds them.
"""

from __future__ import annotations

import numpy as np

from pretrain.trajectories import Samples, sample_episodes
from pretrain.validation import evaluation_mode
from toolkit.agents import BCAgent
from toolkit.constants import TRAIN_MAX_STEPS
from toolkit.models.inputs import window_ids
from toolkit.offline.expert import optimal_actions


def dagger_samples(model, dataset, count: int, seq_len: int, beta: float, seed: list[int],
                   acting: str = "sample", episode_offset: int = 0) -> Samples:
    """Samples from ``count`` train episodes played by the beta-mixture of expert and policy.

    Every sample's label is the expert's action at the window's last state. ``episode``
    numbers the rollouts from ``episode_offset`` (so aggregated rounds stay distinct).
    """
    from toolkit.env import step_states

    rng = np.random.default_rng(seed)
    episodes = sample_episodes(dataset, "train", count, rng)
    policy = BCAgent(model, dataset, acting=acting)
    policy.reset(episodes[:, 2], int(rng.integers(2**62)))  # its own generator for the draws
    states = episodes[:, 1].copy()
    targets = episodes[:, 2]
    history = [[int(s)] for s in states]
    running = np.ones(count, bool)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (rows, windows, labels)
    with evaluation_mode(model):
        for _ in range(TRAIN_MAX_STEPS):
            rows = np.flatnonzero(running)
            reachable = dataset.distance[states[rows], targets[rows]] >= 1
            running[rows[~reachable]] = False
            rows = rows[reachable]
            if not len(rows):
                break
            labels = optimal_actions(dataset, states[rows], targets[rows])
            windows = np.stack([window_ids(history[r], seq_len) for r in rows.tolist()])
            parts.append((rows, windows, labels))
            actions = policy.act_on_windows(rows, windows, states[rows], targets[rows], None)
            expert = rng.random(len(rows)) < beta
            actions = np.where(expert, labels, actions)
            nxt, done, _ = step_states(dataset, states[rows], actions, targets[rows])
            states[rows] = nxt
            for r, s in zip(rows[~done].tolist(), nxt[~done].tolist()):
                history[r].append(s)
            running[rows[done]] = False
    rows = np.concatenate([p[0] for p in parts])
    order = np.argsort(rows, kind="stable")  # episode-major, steps in order
    return Samples(windows=np.concatenate([p[1] for p in parts])[order],
                   targets=targets[rows[order]].astype(np.int64),
                   labels=np.concatenate([p[2] for p in parts])[order].astype(np.int64),
                   episode=(rows[order] + episode_offset).astype(np.int64))


def concat_samples(a: Samples, b: Samples) -> Samples:
    """The aggregate of two sample sets (DAgger's growing training set)."""
    return Samples(*(np.concatenate([x, y]) for x, y in zip(
        (a.windows, a.targets, a.labels, a.episode), (b.windows, b.targets, b.labels, b.episode))))


def beta_for_round(round_index: int, beta: float) -> float:
    """The expert's share in round r >= 1: ``beta ** r`` (round 0 is the expert's alone)."""
    return float(beta) ** round_index
