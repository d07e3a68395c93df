"""Model checkpoints: one file each, written atomically, loaded without executing code.

A checkpoint is a plain dict of tensors, numbers, strings and dicts (so that
``torch.load(weights_only=True)`` reads it)::

    {"kind": "pretrain" | "finetune", "model_config": ModelConfig.to_dict(),
     "model_state": state_dict, "dataset_fingerprint": str, "dataset": path,
     "crgnav_version": str, ...stage-specific keys (epoch, metrics, optimizer, rng...)}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from toolkit.errors import CrgnavError
from toolkit.io import load_torch, save_torch
from toolkit.models.config import ModelConfig
from toolkit.models.nav import NavModel, build_model


def save_checkpoint(path: str | Path, kind: str, model: NavModel, dataset, **extra: Any) -> None:
    from toolkit import __version__

    save_torch(path, {
        "kind": kind,
        "model_config": model.config.to_dict(),
        "model_state": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "dataset_fingerprint": dataset.fingerprint,
        "dataset": str(dataset.path),
        "crgnav_version": __version__,
        **extra,
    })


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict:
    ckpt = load_torch(path)
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model_state" not in ckpt:
        raise CrgnavError(f"{path} is not a crgnav model checkpoint")
    if kind is not None and ckpt.get("kind") != kind:
        raise CrgnavError(f"{path} is a {ckpt.get('kind')!r} checkpoint, expected {kind!r}")
    return ckpt


def model_from_checkpoint(ckpt: dict, dataset=None) -> NavModel:
    """Rebuild the model of a checkpoint; check it fits ``dataset``'s observations."""
    cfg = ModelConfig.from_dict(ckpt["model_config"])
    if dataset is not None:
        c, h, w = dataset.feature_shape
        if (cfg.feature_channels, *cfg.feature_hw) != (c, h, w) or cfg.appearance_dim != dataset.appearance_dim:
            raise CrgnavError(
                f"checkpoint expects features {(cfg.feature_channels, *cfg.feature_hw)} and appearance "
                f"{cfg.appearance_dim}, but {dataset.path} has {(c, h, w)} and {dataset.appearance_dim}"
            )
    model = build_model(cfg)
    missing, unexpected = model.load_state_dict(ckpt["model_state"], strict=False)
    if missing or unexpected:
        raise CrgnavError(
            f"checkpoint does not match its own model config ({len(missing)} missing, {len(unexpected)} unexpected keys)"
        )
    return model
