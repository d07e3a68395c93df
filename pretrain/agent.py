"""The behaviour-cloning agent: a pretraining checkpoint acting greedily with its action head.

    toolkit evaluate --dataset smoke.h5 --split val --agent runs/pretrain/best.pt

Importing this module registers the loader for ``"pretrain"`` checkpoints with
:func:`toolkit.agents.register_checkpoint_loader` (``toolkit.agents`` imports it lazily). Each
lockstep step builds the window of the last L states of every running episode from the
evaluator's history (:func:`toolkit.models.inputs.window_ids`), gathers all of them in one
batch and runs one forward pass (:func:`pretrain.train.batch_logits`, shared with training) (chunks of ``batch_size`` rows bound the memory).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from pretrain.train import batch_logits
from toolkit.agents import register_checkpoint_loader
from toolkit.models.checkpoint import model_from_checkpoint
from toolkit.models.inputs import window_ids


class BCAgent:
    """argmax of ``model.action_head(model.represent(window), target)`` at the last frame."""

    def __init__(self, model, dataset, name: str = "pretrain", batch_size: int = 256) -> None:
        self.model = model.eval()
        self.dataset = dataset
        self.name = name
        self.batch_size = batch_size
        self.seq_len = model.config.seq_len

    def reset(self, targets: np.ndarray, seed: int) -> None:
        pass  # greedy and memoryless beyond the window: nothing to reset

    def act(self, rows, states, targets, prev_actions, history) -> np.ndarray:
        windows = np.stack([window_ids(history[r], self.seq_len) for r in rows.tolist()])  # (b, L)
        targets = np.asarray(targets, dtype=np.int64)
        actions = np.empty(len(rows), np.int64)
        with torch.inference_mode():
            for i in range(0, len(rows), self.batch_size):
                sl = slice(i, i + self.batch_size)
                logits = batch_logits(self.model, self.dataset, windows[sl], targets[sl])  # (b, 6)
                actions[sl] = logits.argmax(-1).numpy()
        return actions


def load_bc_agent(ckpt: dict, dataset, seed: int, path: Path) -> BCAgent:
    model = model_from_checkpoint(ckpt, dataset)
    return BCAgent(model, dataset, name=f"pretrain:{Path(path).name}")


register_checkpoint_loader("pretrain", load_bc_agent)
