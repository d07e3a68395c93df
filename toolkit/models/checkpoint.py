"""Model checkpoints: one file each, written atomically, loaded without executing code.

A checkpoint is a plain dict of tensors, numbers, strings and dicts (so that
``torch.load(weights_only=True)`` reads it)::

    {"kind": "pretrain" | "finetune", "model_config": ModelConfig.to_dict(),
     "model_class": "module:Class" of the extractor (for error messages; never imported),
     "model_state": state_dict, "observation_contract": observation_contract(dataset),
     "dataset_fingerprint": str, "dataset": path, "crgnav_version": str,
     ...stage-specific keys (epoch, metrics, optimizer, rng...)}

The model kind is ``model_config["variant"]`` (its options ``model_config["options"]``):
loading a checkpoint imports no code (:func:`checkpoint_config`; a kind of the user's own
needs the command's ``--model``, docs/models.md).

Two checks use what a checkpoint records about its dataset:

- :func:`check_compatible` (loading an agent, initialising from a checkpoint): the dataset
  must produce the same *observations*, i.e. the same ``observation_contract``: category
  list, feature shape (C, h, w), appearance width Ca, backbone identity (a random backbone's
  seed included), image size and perception (mode, node-row rule, the learned detector:
  ``toolkit.offline.perception.contract_perception``). The rooms (their seed, counts, room
  types) and the noise levels of noisy perception may differ: that is how an agent is
  scored on fresh rooms. A checkpoint whose contract does not record perception is not checked on it.
  ``perception_shift=True`` (``toolkit evaluate --perception-shift``) waives the perception
  field alone, to score a model on node rows of another perception (the detector-quality
  dial); every shape and the backbone are still checked. :func:`perception_difference` says what
  differed, for the result file.
- :func:`check_same_dataset` (resuming a run) compares ``dataset_fingerprint`` (the whole
  build config): the same dataset.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from toolkit.constants import CATEGORIES
from toolkit.errors import CrgnavError
from toolkit.io import load_torch, save_torch
from toolkit.models.config import ModelConfig
from toolkit.models.nav import NavModel, build_model
from toolkit.offline.perception import contract_perception

CONTRACT_FIELDS = ("categories", "feature_shape", "appearance_dim", "backbone", "image_size", "perception")


def observation_contract(dataset) -> dict[str, Any]:
    """What a model reads from ``dataset``'s observations, as plain JSON-able values.

    ``{"categories": [...], "feature_shape": [C, h, w], "appearance_dim": Ca,
    "backbone": {"arch", "weights", "seed" | "source" | "sha256"}, "image_size": H,
    "perception": {"mode", "rule", "detector"?}}``; a value the dataset does not record (an
    in-memory stand-in without file attributes) is None.
    A backbone loaded from a file is identified by its sha256, not by where the file was.
    """
    attrs = getattr(dataset, "attrs", None) or {}
    backbone = None
    if "backbone" in attrs:
        backbone = json.loads(attrs["backbone"])
        if isinstance(backbone, dict):
            backbone = {k: v for k, v in backbone.items() if k != "path"}
    return {
        "categories": list(json.loads(attrs["categories"])) if "categories" in attrs else list(CATEGORIES),
        "feature_shape": [int(v) for v in dataset.feature_shape],
        "appearance_dim": int(dataset.appearance_dim),
        "backbone": backbone,
        "image_size": int(attrs["image_size"]) if "image_size" in attrs else None,
        "perception": contract_perception(attrs) if attrs else None,
    }


def check_compatible(checkpoint: dict, dataset, source: str | Path | None = None,
                     perception_shift: bool = False) -> None:
    """Raise a one-line ``CrgnavError`` unless ``dataset`` gives the observations the model of
    ``checkpoint`` was trained on (:func:`observation_contract`); ``source`` names the checkpoint.
    ``perception_shift``: accept node rows of another perception (mode, row rule, detector);
    the other fields still have to match. A refusal of perception names the option.

    Checkpoints written before the contract was recorded are checked on what their model
    config holds (feature shape, appearance width): their backbone and image size cannot be
    checked, and a note says so when the dataset's build config differs from theirs.
    """
    name = f"{source}" if source is not None else "the checkpoint"
    have = observation_contract(dataset)
    want = checkpoint.get("observation_contract")
    if want is not None and not isinstance(want, dict):
        raise CrgnavError(f"{name}: its observation_contract is a {type(want).__name__}, expected a dict "
                          "(not a checkpoint crgnav wrote)")
    legacy = want is None
    if legacy:
        cfg = checkpoint.get("model_config")
        if cfg is None:
            return  # not a model checkpoint: nothing recorded to check
        want = {"feature_shape": [int(cfg.get("feature_channels", 512)), *(int(v) for v in cfg.get("feature_hw", (4, 4)))],
                "appearance_dim": int(cfg.get("appearance_dim", 256))}
    problems = []
    for key in CONTRACT_FIELDS:
        a, b = want.get(key), have[key]
        if a is not None and b is not None and a != b and not (key == "perception" and perception_shift):
            problems.append(_difference(key, a, b))
    if problems:
        note = (" (an older checkpoint without an observation contract: its backbone and image size"
                " cannot be checked)") if legacy else ""
        raise CrgnavError(f"{name} does not fit the observations of {getattr(dataset, 'path', 'the dataset')}: "
                          f"{'; '.join(problems)}{note}")
    fingerprint = checkpoint.get("dataset_fingerprint")
    if legacy and fingerprint is not None and fingerprint != getattr(dataset, "fingerprint", fingerprint):
        print(f"note: {name} records no observation contract: its backbone and image size cannot be "
              f"checked against {getattr(dataset, 'path', 'the dataset')} (built with another config)",
              file=sys.stderr)


def perception_difference(checkpoint: dict, dataset) -> dict:
    """The perception a checkpoint's model was trained on and the one ``dataset``'s node rows
    come from (``contract_perception``: mode, row rule, learned detector; None where unrecorded),
    and whether they differ: ``{"checkpoint", "dataset", "differs"}``."""
    want = checkpoint.get("observation_contract")
    trained = want.get("perception") if isinstance(want, dict) else None
    scored = observation_contract(dataset)["perception"]
    return {"checkpoint": trained, "dataset": scored,
            "differs": trained is not None and scored is not None and trained != scored}


def check_same_dataset(checkpoint: dict, dataset, source: str | Path) -> None:
    """Raise a one-line ``CrgnavError`` unless ``dataset`` was built with the config the run
    in ``checkpoint`` was trained on (resuming continues on the same dataset, not only one
    with the same observations)."""
    if checkpoint.get("dataset_fingerprint") != dataset.fingerprint:
        raise CrgnavError(f"cannot resume {source}: it was trained on a dataset built with config "
                          f"{checkpoint.get('dataset_fingerprint')}, but {dataset.path} was built with "
                          f"{dataset.fingerprint}")


def _difference(key: str, want: Any, have: Any) -> str:
    """One field's difference: ``key: checkpoint X, dataset Y``."""
    if key == "categories":
        i = next((i for i, (a, b) in enumerate(zip(want, have)) if a != b), min(len(want), len(have)))

        def at(cats: list) -> str:
            return repr(cats[i]) if i < len(cats) else f"end of the list ({len(cats)} categories)"

        return f"categories differ at index {i} (checkpoint {at(want)}, dataset {at(have)})"
    if key == "perception" and isinstance(want, dict) and isinstance(have, dict):
        diff = ", ".join(f"{k} {_show(want.get(k))} vs {_show(have.get(k))}"
                         for k in sorted(set(want) | set(have)) if want.get(k) != have.get(k))
        return (f"perception: trained on {want.get('mode')} node rows, the dataset's are {have.get('mode')} "
                f"({diff}; checkpoint vs dataset; toolkit evaluate --perception-shift scores it anyway)")
    text = f"{key}: checkpoint {_show(want)}, dataset {_show(have)}"
    if (key == "backbone" and isinstance(want, dict) and isinstance(have, dict)
            and want.get("weights") == have.get("weights") == "random" and want.get("seed") != have.get("seed")):
        text += " (a random backbone's seed is the dataset's build --seed)"
    return text


def _show(value: Any) -> str:
    return json.dumps(value, sort_keys=True) if isinstance(value, dict | list) else repr(value)


def save_checkpoint(path: str | Path, kind: str, model: NavModel, dataset, **extra: Any) -> None:
    from toolkit import __version__

    save_torch(path, {
        "kind": kind,
        "model_config": model.config.to_dict(),
        "model_class": f"{type(model.extractor).__module__}:{type(model.extractor).__qualname__}",
        "model_state": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "observation_contract": observation_contract(dataset),
        "dataset_fingerprint": dataset.fingerprint,
        "dataset": str(dataset.path),
        "crgnav_version": __version__,
        **extra,
    })


def check_model_checkpoint(ckpt: Any, source: str | Path | None = None) -> dict:
    """A model checkpoint's structure and weights: a dict ``model_config``, a state dict of
    tensors, and only finite weights (a NaN weight would score 0 without any other sign)."""
    import torch

    name = f"{source}" if source is not None else "the checkpoint"
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model_state" not in ckpt:
        raise CrgnavError(f"{name} is not a crgnav model checkpoint (no model_config or model_state)")
    if not isinstance(ckpt["model_config"], dict):
        raise CrgnavError(f"{name}: model_config is a {type(ckpt['model_config']).__name__}, expected a dict")
    state = ckpt["model_state"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CrgnavError(f"{name}: model_state is not a state dict of tensors")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CrgnavError(f"{name} holds non-finite weights in {len(bad)} tensors (first {bad[0]}); "
                          f"refusing a corrupt or diverged model")
    return ckpt


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict:
    ckpt = check_model_checkpoint(load_torch(path), path)
    if kind is not None and ckpt.get("kind") != kind:
        raise CrgnavError(f"{path} is a {ckpt.get('kind')!r} checkpoint, expected {kind!r}")
    return ckpt


def checkpoint_config(ckpt: dict, source: str | Path | None = None) -> ModelConfig:
    """The model config of a checkpoint, its kind known to this process (built in,
    registered, an entry point, or named by this command's ``--model``); else one
    ``CrgnavError`` naming the checkpoint and what to pass. Imports no code of its own."""
    from toolkit.models.registry import extractor_class

    cfg = ModelConfig.from_dict(ckpt["model_config"])
    try:
        extractor_class(cfg.variant)
    except CrgnavError as exc:
        recorded = ckpt.get("model_class")
        hint = f" (its class: {recorded[:200]})" if isinstance(recorded, str) and recorded != cfg.variant else ""
        raise CrgnavError(f"{source or 'the checkpoint'}: {exc}{hint}") from None
    return cfg


def model_from_checkpoint(ckpt: dict, dataset=None, source: str | Path | None = None) -> NavModel:
    """Rebuild the model of a checkpoint; check it fits ``dataset``'s observations
    (:func:`check_compatible`)."""
    check_model_checkpoint(ckpt, source)
    cfg = checkpoint_config(ckpt, source)
    if dataset is not None:
        check_compatible(ckpt, dataset, source)
    model = build_model(cfg)
    try:
        missing, unexpected = model.load_state_dict(ckpt["model_state"], strict=False)
    except RuntimeError as exc:  # a tensor of the wrong shape
        first = next((line.strip() for line in str(exc).splitlines() if "size mismatch" in line), "")
        raise CrgnavError(f"{source or 'the checkpoint'}: weights do not fit its own model config "
                          f"({first[:160] or 'tensor shapes differ'})") from None
    if missing or unexpected:
        raise CrgnavError(
            f"checkpoint does not match its own model config ({len(missing)} missing, {len(unexpected)} unexpected keys)"
        )
    return model
