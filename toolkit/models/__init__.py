"""CRG-TSR, its ablations and the Baseline: one ``ModelConfig``, one ``NavModel``."""

from toolkit.models.config import ModelConfig
from toolkit.models.inputs import Observations
from toolkit.models.nav import NavModel, build_model

__all__ = ["ModelConfig", "NavModel", "Observations", "build_model"]
