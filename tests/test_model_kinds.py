"""A model kind is one module plus one registry line: a kind defined here is pretrained,
fine-tuned with A3C workers and scored by the standard code, with no other edit."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from pretrain.config import PretrainConfig
from pretrain.train import pretrain
from rl.config import FinetuneConfig
from rl.train import finetune
from toolkit.agents import load_agent
from toolkit.evaluate import evaluate_agent
from toolkit.models.config import NODE_WIDTH, ModelConfig
from toolkit.models.extractor import check_observations, node_features
from toolkit.models.registry import MODEL_KINDS, register_model_kind
from toolkit.testing import SMALL_PRETRAIN


class MeanPoolExtractor(nn.Module):
    """The kind under test: the current frame's detection rows and its mean-pooled backbone
    map, one linear layer. It reads nothing but the extractor interface."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.fc = nn.Linear(22 * NODE_WIDTH + cfg.feature_channels, 24)
        self.rep_dim = 24

    def forward(self, obs, return_maps: bool = False):
        check_observations(obs, self.cfg)
        now = self.cfg.seq_len - 1
        rows = node_features(obs)[:, now:, :, :NODE_WIDTH].flatten(2)  # (B, T, 22 * NODE_WIDTH)
        pooled = obs.features[:, now:].mean((-1, -2))  # (B, T, C)
        return torch.relu(self.fc(torch.cat([rows, pooled], -1))), {}


@pytest.mark.slow
def test_a_kind_defined_outside_crgnav_trains_finetunes_and_scores(synthetic_dataset, synthetic, tmp_path):
    register_model_kind("test-mean-pool", MeanPoolExtractor)  # the one registry line
    try:
        pre = tmp_path / "pretrain"
        results = pretrain(PretrainConfig(dataset=str(synthetic_dataset), out=str(pre), model="test-mean-pool",
                                          **{k: v for k, v in SMALL_PRETRAIN.items() if k not in ("layers", "heads")}))
        assert results["model_config"]["variant"] == "test-mean-pool"
        fine = tmp_path / "finetune"
        cfg = FinetuneConfig(dataset=str(synthetic_dataset), out=str(fine), init=str(pre / "best.pt"), workers=1,
                             steps=60, num_steps=10, eval_every=1000, eval_episodes=6, progress=False)
        assert finetune(cfg) == 0  # the worker process builds the kind too
        for path in (pre / "best.pt", fine / "best.pt"):
            agent = load_agent(str(path), synthetic)
            assert isinstance(agent.model.extractor, MeanPoolExtractor)
            result = evaluate_agent(synthetic, "val", agent, runs=1, episodes_limit=6)
            assert result["overall"]["episodes"] == 6
    finally:
        MODEL_KINDS.pop("test-mean-pool", None)
