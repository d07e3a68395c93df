"""Per-state rows read from the dataset file on demand, for datasets larger than memory.

The backbone maps are most of a dataset's bytes (16 KB a state at 128 px): a
1,000-room dataset holds about 26 GB of them. :class:`FileRows` reads like the in-memory
(S, ...) array (``rows[states]`` returns a copy), but reads the requested states from each
scene's dataset in the file (below: how). Each process opens the file itself
(a spawned worker reopens it on first use), so workers share nothing but the file and the
page cache.

Two things keep the reads cheap (``benchmarks/bench_rl.py`` with ``CRGNAV_FEATURES=file``):

- the requested states of a scene are read as runs of consecutive rows, one slice each:
  h5py's fancy indexing with a list of scattered rows costs several times as much per row;
- each process keeps the rows it read last (``RECENT_BYTES``, 8 MB: about 500 states at
  128 px). Acting reads a window of L frames per step, L - 1 of which the previous step
  read, and an A3C update recomputes the steps its worker has just played, so most rows
  come from there.
"""

from __future__ import annotations

import os
from collections import OrderedDict

import h5py
import numpy as np

from toolkit.errors import CrgnavError

CHUNK_CACHE_BYTES = 64 * 1024
RECENT_BYTES = 8 * 1024 * 1024
RUN_GAP = 2  # rows this close are read in one slice (the rows between come along)


class FileRows:
    """Rows ``name`` of the scenes ``scene_ids`` of ``path``, concatenated in that order."""

    def __init__(self, path: str, name: str, scene_ids: list[str], counts: list[int],
                 row_shape: tuple[int, ...], dtype):
        self.path, self.name, self.scene_ids = str(path), name, list(scene_ids)
        self.offsets = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        self.row_shape, self._dtype = tuple(row_shape), np.dtype(dtype)
        row_bytes = max(1, int(np.prod(self.row_shape, dtype=np.int64)) * self._dtype.itemsize)
        self.recent_rows = max(64, RECENT_BYTES // row_bytes)
        self._file: h5py.File | None = None
        self._pid = -1
        self._recent: OrderedDict[int, np.ndarray] = OrderedDict()  # state -> row, oldest first

    @property
    def shape(self) -> tuple[int, ...]:
        return (int(self.offsets[-1]), *self.row_shape)

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self._dtype.itemsize

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _datasets(self) -> list[h5py.Dataset]:
        if self._file is None or self._pid != os.getpid():
            self._recent = OrderedDict()  # a forked worker starts its own
            # a small chunk cache: reads are random, and h5py's default (1 MB per open
            # dataset) would grow to a megabyte per scene in every worker
            self._file = h5py.File(self.path, "r", rdcc_nbytes=CHUNK_CACHE_BYTES)
            self._pid = os.getpid()
            self._sets = [self._file["scenes"][sid][self.name] for sid in self.scene_ids]
        return self._sets

    def __getitem__(self, states) -> np.ndarray:
        states = np.asarray(states, dtype=np.int64)
        flat = states.reshape(-1)
        if len(flat) and (flat.min() < 0 or flat.max() >= len(self)):
            raise IndexError(f"state ids outside 0..{len(self) - 1}")
        datasets = self._datasets()
        wanted, inverse = np.unique(flat, return_inverse=True)
        rows = np.empty((len(wanted), *self.row_shape), self._dtype)
        recent, missing = self._recent, []
        for k, state in enumerate(wanted.tolist()):
            row = recent.get(state)
            if row is None:
                missing.append(k)
            else:
                rows[k] = row
                recent.move_to_end(state)
        if missing:
            read = self._read(datasets, wanted[missing])
            rows[missing] = read
            for state, row in zip(wanted[missing].tolist(), read, strict=True):
                recent[state] = row.copy()  # its own bytes: a view would keep all of ``read`` alive
            while len(recent) > self.recent_rows:
                recent.popitem(last=False)
        return rows[inverse].reshape(*states.shape, *self.row_shape)

    def _read(self, datasets: list[h5py.Dataset], states: np.ndarray) -> np.ndarray:
        """Rows of the increasing global ``states`` from the file: per scene, one slice per run
        of nearby rows."""
        out = np.empty((len(states), *self.row_shape), self._dtype)
        scene = np.searchsorted(self.offsets, states, side="right") - 1
        for i in np.unique(scene):
            where = np.flatnonzero(scene == i)  # increasing: states are sorted
            local = states[where] - self.offsets[i]
            starts = np.concatenate([[0], np.flatnonzero(np.diff(local) > RUN_GAP) + 1])
            for a, b in zip(starts, [*starts[1:], len(local)], strict=True):
                first, last = int(local[a]), int(local[b - 1])
                try:
                    block = datasets[i][first : last + 1]
                except OSError as exc:  # a failed checksum, a truncated chunk
                    raise CrgnavError(f"{self.path}: {self.name} of scene {self.scene_ids[i]} is corrupt "
                                      f"({' '.join(str(exc).split())[:100]}); toolkit inspect lists every "
                                      "problem") from None
                out[where[a:b]] = block[local[a:b] - first]
        return out

    def dense(self) -> np.ndarray:
        return np.concatenate([d[()] for d in self._datasets()]) if self.scene_ids else \
            np.zeros(self.shape, self._dtype)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_file"], state["_pid"], state["_recent"] = None, -1, OrderedDict()
        state.pop("_sets", None)
        return state
