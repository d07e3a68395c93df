"""The model's input: windows of per-state observations, gathered from dataset arrays.

Everything that feeds a model (pretraining batches, the evaluator, A3C acting and the
batched rollout recompute) builds an :class:`Observations` with :func:`gather`, so the
padding convention is defined once: a state id of -1 is a frame before the episode start,
all zeros with ``valid = False``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from toolkit.offline.dataset import OfflineDataset


class Observations(NamedTuple):
    """A batch of frame sequences. ``T'`` = output steps T + L - 1 (window length L)."""

    features: torch.Tensor  # (B, T', C, h, w) float32 backbone map
    nodes: torch.Tensor  # (B, T', 22, 7) float32 detection boxes, confidence, label, depth
    appearance: torch.Tensor  # (B, T', 22, Ca) float32
    present: torch.Tensor  # (B, T', 22) bool
    valid: torch.Tensor  # (B, T') bool: False for padding before the episode start
    target: torch.Tensor  # (B,) int64 target category

    def to(self, device: torch.device | str) -> Observations:
        return Observations(*(t.to(device) for t in self))


def gather(dataset: OfflineDataset, state_ids: np.ndarray, target: np.ndarray) -> Observations:
    """Observations for ``state_ids`` (B, T') of global ids, -1 meaning padding."""
    state_ids = np.asarray(state_ids, dtype=np.int64)
    if state_ids.ndim == 1:
        state_ids = state_ids[:, None]
    valid = state_ids >= 0
    idx = np.where(valid, state_ids, 0)
    rows = torch.from_numpy(idx.reshape(-1))
    padding = None if valid.all() else torch.from_numpy(~valid)

    def take(array: np.ndarray) -> torch.Tensor:
        # torch's gather and float16 -> float32 conversion: 1 ms for a batch of 64 windows of
        # the standard preset where numpy's fancy index + astype took 9 (no SIMD half casts)
        if array.flags.writeable:  # torch.from_numpy views it (and warns on read-only arrays)
            out = torch.from_numpy(array).index_select(0, rows).view(*idx.shape, *array.shape[1:])
        else:
            out = torch.from_numpy(array[idx])  # fancy indexing copies: a writeable array
        out = out.to(torch.float32)
        if padding is not None:
            out[padding] = 0.0
        return out

    present = torch.from_numpy(dataset.present[idx] & valid[..., None])
    return Observations(
        features=take(dataset.features),
        nodes=take(dataset.nodes),
        appearance=take(dataset.appearance),
        present=present,
        valid=torch.from_numpy(valid),
        target=torch.as_tensor(np.asarray(target, dtype=np.int64).reshape(-1)),
    )


def window_ids(history: list[int] | np.ndarray, length: int) -> np.ndarray:
    """The last ``length`` state ids of an episode's history, left-padded with -1."""
    history = list(history)[-length:]
    return np.array([-1] * (length - len(history)) + history, dtype=np.int64)
