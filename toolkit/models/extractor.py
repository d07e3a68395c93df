"""The extractor interface: what every model kind receives and returns, and the helpers
they share.

A model kind is an ``nn.Module`` class registered in :mod:`toolkit.models.registry`; the
:class:`~toolkit.models.nav.NavModel` around it adds what every kind shares (the pretraining
action head, the goal head, the A3C policy), so a new kind is one module of this shape::

    class MyExtractor(nn.Module):
        def __init__(self, cfg: ModelConfig) -> None:
            super().__init__()
            self.rep_dim = ...              # width of F, what the heads and the policy read
        def forward(self, obs: Observations, return_maps: bool = False):
            t = check_observations(obs, self.cfg)   # T = T' - L + 1 output steps
            ...
            return rep, maps                # rep (B, T, rep_dim); maps: {name: tensor} for
                                            # the figures (empty unless return_maps)

``obs`` (:class:`~toolkit.models.inputs.Observations`) holds windows of T' = T + L - 1
frames (L = ``cfg.seq_len``); output step t reads frames t .. t + L - 1, the last one being
the current frame. ``obs.target`` (B,) is the target category; :func:`node_features` builds
the per-category node rows X with the target indicator. An extractor that reads only the
current frame takes ``[:, cfg.seq_len - 1:]``. It runs under the precision context of the
call (``NavModel._precision``); ``rep`` may be bf16, NavModel casts it to fp32.
"""

from __future__ import annotations

import torch
from torch import Tensor

from toolkit.constants import NUM_CATEGORIES
from toolkit.errors import CrgnavError
from toolkit.models.config import ModelConfig
from toolkit.models.inputs import Observations

N = NUM_CATEGORIES


def node_features(obs: Observations) -> Tensor:
    """X (B, T', N, NODE_WIDTH + Ca) = [x1, y1, x2, y2, conf, label, depth, target indicator,
    appearance],
    zero on every row whose category is absent or whose frame is padding."""
    mask = obs.present & obs.valid[..., None]  # (B, T', N)
    is_target = torch.arange(N, device=mask.device) == obs.target[:, None, None]  # (B, 1, N)
    indicator = (is_target & mask).to(obs.nodes.dtype)[..., None]
    x = torch.cat([obs.nodes, indicator, obs.appearance], -1)
    return x * mask[..., None].to(x.dtype)


def windows(x: Tensor, length: int) -> Tensor:
    """(B, T', ...) -> (B, T, L, ...): sliding windows along time (a view)."""
    if x.shape[1] == length:  # T = 1, every batch of acting, pretraining and a rollout update:
        return x.unsqueeze(1)  # a plain view; unfold's backward is a slow scatter-add
    w = x.unfold(1, length, 1)  # (B, T, ..., L)
    return w.movedim(-1, 2)


def check_observations(obs: Observations, cfg: ModelConfig) -> int:
    """Validate input shapes; return T."""
    b, tp = obs.valid.shape
    t = tp - cfg.seq_len + 1
    if t < 1:
        raise CrgnavError(f"observations have {tp} frames, need at least seq_len={cfg.seq_len}")
    if tuple(obs.features.shape[2:]) != (cfg.feature_channels, *cfg.feature_hw):
        raise CrgnavError(
            f"feature map {tuple(obs.features.shape[2:])} does not match the model's "
            f"({cfg.feature_channels}, {cfg.feature_hw[0]}, {cfg.feature_hw[1]})"
        )
    if obs.appearance.shape[-1] != cfg.appearance_dim:
        raise CrgnavError(f"appearance width {obs.appearance.shape[-1]} != model's {cfg.appearance_dim}")
    return t


def target_rows(x: Tensor, target: Tensor) -> Tensor:
    """x (B, T, N, d) -> (B, T, d): each row's target-category node."""
    b, t, _, d = x.shape
    return x.gather(2, target.view(b, 1, 1, 1).expand(b, t, 1, d)).squeeze(2)
