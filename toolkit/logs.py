"""Training logs shared by every stage: ``OUT/log.jsonl`` rows and TensorBoard scalars in ``OUT/tb/``.

One folder name and one naming scheme, so runs of different stages sit side by side in one
``tensorboard --logdir runs`` view: ``train/loss``, ``train/lr``, ``val/sr``, ``val/spl``,
``val/accuracy``, ... A log row's ``train_X`` / ``val_X`` key (pretraining) becomes
``train/X`` / ``val/X``; the rows of a stage that logs plain keys under a ``kind``
(fine-tuning: ``kind: "train"`` rows with ``loss``, ``kind: "val"`` rows with ``sr``) get
that kind as the prefix. ``toolkit visualize --curves`` reads the jsonl rows themselves.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

TB_DIR = "tb"
# bookkeeping keys of a row: the x axis or labels, not curves
NOT_SCALARS = frozenset({"kind", "time", "episodes", "steps", "updates", "epoch", "round", "seconds", "init",
                         "rank", "world_size", "elapsed"})


def scalar_tags(row: dict[str, Any], prefix: str | None = None) -> dict[str, float]:
    """TensorBoard tag -> value for the numeric entries of a log row (see the module docstring)."""
    tags = {}
    for key, value in row.items():
        if key in NOT_SCALARS or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if not math.isfinite(value):
            continue
        if prefix is not None:
            tag = f"{prefix}/{key}"
        elif key.startswith(("train_", "val_")):
            tag = key.replace("_", "/", 1)
        else:
            tag = f"train/{key}"  # e.g. the learning rate
        tags[tag] = float(value)
    return tags


def tensorboard_writer(out: str | Path):
    """A SummaryWriter on ``OUT/tb``, or None when tensorboard is not installed (it is optional)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(Path(out) / TB_DIR))


def write_scalars(writer, row: dict[str, Any], step: int, prefix: str | None = None) -> None:
    """Add a row's scalars (:func:`scalar_tags`) at ``step``; nothing without a writer."""
    if writer is None:
        return
    for tag, value in scalar_tags(row, prefix).items():
        writer.add_scalar(tag, value, step)
