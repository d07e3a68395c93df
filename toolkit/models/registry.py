"""The model kinds: one table from the name ``--model`` takes to its extractor class.

A kind is an extractor module (:mod:`toolkit.models.extractor` says what it receives and
returns); :class:`~toolkit.models.nav.NavModel` adds the heads every kind shares. Adding a
built-in kind is its module plus one line in :data:`MODEL_KINDS`; code outside crgnav (a
test, a user's package) calls :func:`register_model_kind` before building the model.
"""

from __future__ import annotations

from torch import nn

from toolkit.errors import CrgnavError
from toolkit.models.crgtsr import CRGTSR
from toolkit.models.references import BaselineExtractor, DetectionExtractor

MODEL_KINDS: dict[str, type[nn.Module]] = {
    "crg-tsr": CRGTSR,  # the paper's model and its ablations
    "baseline": BaselineExtractor,  # the paper's Baseline
    "detection": DetectionExtractor,  # a detection-only reference, not in the paper
}
BUILT_IN_KINDS = tuple(MODEL_KINDS)


def register_model_kind(name: str, extractor: type[nn.Module]) -> None:
    """Make ``--model name`` (``ModelConfig.variant``) build ``extractor``, in this process
    and in the worker processes it starts (:func:`registered_kinds`)."""
    if not isinstance(name, str) or not name or name in MODEL_KINDS and MODEL_KINDS[name] is not extractor:
        raise ValueError(f"model kind {name!r} is taken or not a name")
    MODEL_KINDS[name] = extractor


def registered_kinds() -> dict[str, type[nn.Module]]:
    """The kinds registered beyond the built-in ones: what a worker process is handed
    (classes pickle by reference, so the worker imports their modules) to build them too."""
    return {k: v for k, v in MODEL_KINDS.items() if k not in BUILT_IN_KINDS}


def extractor_class(name: str) -> type[nn.Module]:
    """The extractor of the kind ``name``; an unknown name is one CrgnavError."""
    try:
        return MODEL_KINDS[name]
    except (KeyError, TypeError):
        raise CrgnavError(f"unknown model kind {name!r}; known: {', '.join(MODEL_KINDS)}") from None
