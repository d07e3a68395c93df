"""The references CRG-TSR is measured against: the paper's Baseline and a detection-only MLP
(not in the paper), both reading the current frame only."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from toolkit.models.config import NODE_WIDTH, ModelConfig
from toolkit.models.extractor import N, check_observations, node_features
from toolkit.models.inputs import Observations


class BaselineExtractor(nn.Module):
    """The paper's vanilla Baseline: flattened node features X of the current frame and the
    globally average-pooled backbone map, concatenated, one linear + ReLU. It reads only the
    last frame of each window (the input contract T' = T + L - 1 is kept)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.fc = nn.Linear(N * cfg.node_dim + cfg.feature_channels, cfg.baseline_dim)
        self.rep_dim = cfg.baseline_dim

    def forward(self, obs: Observations, return_maps: bool = False) -> tuple[Tensor, dict[str, Tensor]]:
        check_observations(obs, self.cfg)
        length = self.cfg.seq_len
        x = node_features(obs)[:, length - 1 :].flatten(2)  # (B, T, N * Cn)
        pooled = obs.features[:, length - 1 :].mean((-1, -2))  # (B, T, C)
        return F.relu(self.fc(torch.cat([x, pooled], -1))), {}



class DetectionExtractor(nn.Module):
    """A reference outside the paper: a 2-layer MLP on the current frame's raw detection rows
    (box, confidence, label, depth, target indicator per category), no appearance and no
    backbone map. It reads only the last frame of each window."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        width = cfg.bc_hidden
        self.mlp = nn.Sequential(nn.Linear(N * NODE_WIDTH, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.rep_dim = width

    def forward(self, obs: Observations, return_maps: bool = False) -> tuple[Tensor, dict[str, Tensor]]:
        check_observations(obs, self.cfg)
        x = node_features(obs)[:, self.cfg.seq_len - 1 :, :, :NODE_WIDTH].flatten(2)  # (B, T, N * NODE_WIDTH)
        return self.mlp(x), {}
