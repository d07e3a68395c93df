"""The state grid, its transitions, the networkx state graph and distances to goals.

A state is (x, z, rotation, horizon) on the 0.25 m grid. Transitions follow the AI2-THOR
convention (docs/dataset.md, ``toolkit/constants.py``):
MoveAhead moves one grid step along the heading (diagonals move both axes), RotateLeft /
RotateRight turn 45 degrees, LookUp / LookDown switch the horizon between 0 and 30. A
blocked move, LookUp at 0 and LookDown at 30 leave the state unchanged.
"""

from __future__ import annotations

import networkx as nx
import numpy as np

from toolkit.constants import (
    GRID_SIZE,
    HORIZONS,
    LOOK_DOWN,
    LOOK_UP,
    MOVE_AHEAD,
    MOVE_DELTAS,
    NUM_MOVEMENT_ACTIONS,
    ROTATE_LEFT,
    ROTATE_RIGHT,
    ROTATIONS,
    state_name,
)

_POSES_PER_POSITION = len(ROTATIONS) * len(HORIZONS)


def grid_states(positions: np.ndarray) -> np.ndarray:
    """All states over free positions (P, 2): (P * 16, 4) rows of x, z, rotation, horizon.

    State ``p * 16 + r * 2 + h`` is position p, rotation index r, horizon index h.
    """
    positions = np.asarray(positions, dtype=np.float32).reshape(-1, 2)
    p = len(positions)
    rot = np.tile(np.repeat(np.array(ROTATIONS, np.float32), len(HORIZONS)), p)
    hor = np.tile(np.array(HORIZONS, np.float32), p * len(ROTATIONS))
    xz = np.repeat(positions, _POSES_PER_POSITION, axis=0)
    return np.column_stack([xz, rot, hor]).astype(np.float32)


def grid_transitions(positions: np.ndarray) -> np.ndarray:
    """(S, 5) next-state table for the states of :func:`grid_states` (same order).

    A diagonal MoveAhead also needs one of the two orthogonal cells it passes to be free,
    so the agent cannot squeeze between two obstacles that touch at a corner.
    """
    cells = np.rint(np.asarray(positions, dtype=np.float64).reshape(-1, 2) / GRID_SIZE).astype(np.int64)
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(cells)}
    n_rot, n_hor = len(ROTATIONS), len(HORIZONS)
    s = len(cells) * _POSES_PER_POSITION
    ids = np.arange(s).reshape(len(cells), n_rot, n_hor)
    out = np.repeat(np.arange(s)[:, None], NUM_MOVEMENT_ACTIONS, axis=1)
    for r, rotation in enumerate(ROTATIONS):
        dx, dz = MOVE_DELTAS[rotation]
        for i, (cx, cz) in enumerate(cells):
            j = index.get((int(cx + dx), int(cz + dz)))
            corner_blocked = (int(cx + dx), int(cz)) not in index and (int(cx), int(cz + dz)) not in index
            if j is not None and dx and dz and corner_blocked:
                j = None
            if j is not None:
                out[ids[i, r, :], MOVE_AHEAD] = ids[j, r, :]
    out[ids, ROTATE_LEFT] = np.roll(ids, 1, axis=1)  # rotation - 45
    out[ids, ROTATE_RIGHT] = np.roll(ids, -1, axis=1)  # rotation + 45
    out[ids[:, :, 1], LOOK_UP] = ids[:, :, 0]
    out[ids[:, :, 0], LOOK_DOWN] = ids[:, :, 1]
    return out.astype(np.int32)


def episode_starts(states: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Local ids where an episode for one target may start: horizon 0, not already a goal,
    target reachable (``distance > 1``). Training episodes and the fixed evaluation episodes
    both use this rule, the literature's."""
    return np.flatnonzero((states[:, 3] == 0) & (distance > 1))


def sample_episodes(states: np.ndarray, goal: np.ndarray, dist: np.ndarray, count: int, seed) -> np.ndarray:
    """Fixed evaluation episodes: a reachable target of the scene, a start by
    :func:`episode_starts`. Rows: start (local id), target, L_opt."""
    rng = np.random.default_rng(seed)
    targets = np.flatnonzero(goal.any(axis=0))
    rows = []
    for _ in range(count):
        target = int(rng.choice(targets))
        starts = episode_starts(states, dist[:, target])
        if len(starts) == 0:
            continue
        start = int(rng.choice(starts))
        rows.append((start, target, int(dist[start, target])))
    return np.array(rows, dtype=np.int32).reshape(-1, 3)


def names(states: np.ndarray) -> list[str]:
    return [state_name(float(x), float(z), int(r), int(h)) for x, z, r, h in states]


def scene_graph(states: np.ndarray, transitions: np.ndarray) -> nx.DiGraph:
    """The state graph over local ids; edge attribute ``action`` (lowest index wins)."""
    graph = nx.DiGraph()
    for i, (x, z, r, h) in enumerate(states):
        graph.add_node(i, name=state_name(float(x), float(z), int(r), int(h)),
                       pose=(float(x), float(z), int(r), int(h)))
    for a in reversed(range(transitions.shape[1])):  # lower actions overwrite higher ones
        for u, v in enumerate(transitions[:, a]):
            if u != int(v):
                graph.add_edge(u, int(v), action=a)
    return graph


def goal_distances(graph: nx.DiGraph, goal: np.ndarray) -> np.ndarray:
    """Optimal actions to success from every state for every category (S, N) int16.

    One networkx multi-source Dijkstra on the reversed graph per category; +1 for Done.
    -1 where no goal state is reachable.
    """
    s, n = goal.shape
    out = np.full((s, n), -1, dtype=np.int16)
    reverse = graph.reverse(copy=False)
    for c in range(n):
        sources = np.flatnonzero(goal[:, c]).tolist()
        if not sources:
            continue
        lengths = nx.multi_source_dijkstra_path_length(reverse, sources)
        idx = np.fromiter(lengths.keys(), dtype=np.int64, count=len(lengths))
        val = np.fromiter(lengths.values(), dtype=np.int64, count=len(lengths))
        out[idx, c] = val + 1
    return out


def bfs_distances(transitions: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The same distances by plain backward BFS over the table: an independent check."""
    s, n = goal.shape
    preds: list[list[int]] = [[] for _ in range(s)]
    for u in range(s):
        for v in set(int(v) for v in transitions[u]):
            if v != u:
                preds[v].append(u)
    out = np.full((s, n), -1, dtype=np.int16)
    for c in range(n):
        frontier = np.flatnonzero(goal[:, c]).tolist()
        out[frontier, c] = 1
        d = 1
        while frontier:
            d += 1
            nxt = []
            for v in frontier:
                for u in preds[v]:
                    if out[u, c] == -1:
                        out[u, c] = d
                        nxt.append(u)
            frontier = nxt
    return out
