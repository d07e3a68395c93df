"""The expert: optimal actions read off the dataset's distances.

``distance[s, t]`` counts the actions to success including Done (1 at a goal state), so from a
non-goal state an optimal action is any movement action ``a`` with
``distance[transitions[s, a], t] == distance[s, t] - 1``. Ties are broken deterministically
by the lowest action index, i.e. in the order MoveAhead, RotateLeft, RotateRight, LookUp,
LookDown; at a goal state the expert plays Done. Used by the expert agent, the pretraining
labels and the tests that prove graph, distances, success test and metrics agree.
"""

from __future__ import annotations

import numpy as np

from toolkit.constants import DONE, NUM_MOVEMENT_ACTIONS
from toolkit.errors import CrgnavError


def optimal_actions(dataset, states: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Optimal action (B,) int64 for global ``states`` (B,) and target categories ``targets`` (B,).

    Raises :class:`CrgnavError` when a target is unreachable from its state, or when the
    distances are inconsistent with the goals and transitions (a corrupt dataset).
    """
    states = np.asarray(states, dtype=np.int64).reshape(-1)
    targets = np.broadcast_to(np.asarray(targets, dtype=np.int64), states.shape)
    d = dataset.distance[states, targets].astype(np.int64)  # (B,)
    at_goal = dataset.goal[states, targets]  # (B,)
    if (d < 1).any():
        i = int(np.flatnonzero(d < 1)[0])
        raise CrgnavError(f"target {int(targets[i])} is unreachable from state {int(states[i])}")
    if (at_goal != (d == 1)).any():
        i = int(np.flatnonzero(at_goal != (d == 1))[0])
        raise CrgnavError(f"distance and goal disagree at state {int(states[i])}, target {int(targets[i])}")
    nxt = dataset.transitions[states, :NUM_MOVEMENT_ACTIONS]  # (B, 5)
    nd = dataset.distance[nxt, targets[:, None]]  # (B, 5)
    ok = (nd == (d - 1)[:, None]) & (nd >= 1)
    actions = np.argmax(ok, axis=1)  # first True: the lowest-index optimal action
    bad = ~at_goal & ~ok.any(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise CrgnavError(f"no movement action decreases the distance at state {int(states[i])}")
    return np.where(at_goal, DONE, actions).astype(np.int64)


def optimal_action_sets(dataset, states: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(B, 6) bool: every optimal action at ``states`` for ``targets``: Done alone at a goal
    state, else every movement action that decreases ``distance`` by one (the expert of
    :func:`optimal_actions` plays the lowest-index one). No row is empty for a reachable
    target on a consistent dataset; an unreachable one gives an all-False row."""
    states = np.asarray(states, dtype=np.int64).reshape(-1)
    targets = np.broadcast_to(np.asarray(targets, dtype=np.int64), states.shape)
    d = dataset.distance[states, targets].astype(np.int64)
    at_goal = dataset.goal[states, targets]
    nd = dataset.distance[dataset.transitions[states, :NUM_MOVEMENT_ACTIONS], targets[:, None]]
    out = np.zeros((len(states), NUM_MOVEMENT_ACTIONS + 1), bool)
    out[:, :NUM_MOVEMENT_ACTIONS] = (nd == (d - 1)[:, None]) & (nd >= 1) & ~at_goal[:, None]
    out[:, DONE] = at_goal
    return out
