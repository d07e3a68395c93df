"""What every model kind shares on top of its representation F: the pretraining action
head, the auxiliary goal head and the A3C policy (LSTM, actor, critic).

The policy and the action head also get a learned target-category embedding: the paper's
only target signal, the indicator column, is zero whenever the target is not in view.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from toolkit.constants import NUM_ACTIONS
from toolkit.models.config import ModelConfig
from toolkit.models.extractor import N
from toolkit.models.layers import StackedLSTM


class BCHead(nn.Module):
    """Pretraining action head: MLP on [F, target embedding] -> 6 logits."""

    def __init__(self, rep_dim: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.target_embedding = nn.Embedding(N, cfg.target_embed)
        self.mlp = nn.Sequential(
            nn.Linear(rep_dim + cfg.target_embed, cfg.bc_hidden), nn.ReLU(), nn.Linear(cfg.bc_hidden, NUM_ACTIONS)
        )

    def forward(self, rep: Tensor, target: Tensor) -> Tensor:
        return self.mlp(torch.cat([rep, _per_step(self.target_embedding, target, rep.shape[1])], -1))


class GoalHead(nn.Module):
    """Auxiliary goal detector: MLP on [F, target embedding] -> one logit, "Done would succeed
    here" (``ModelConfig.goal_head``; trained against ``dataset.goal[state, target]``)."""

    def __init__(self, rep_dim: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.target_embedding = nn.Embedding(N, cfg.target_embed)
        self.mlp = nn.Sequential(nn.Linear(rep_dim + cfg.target_embed, cfg.bc_hidden), nn.ReLU(),
                                 nn.Linear(cfg.bc_hidden, 1))

    def forward(self, rep: Tensor, target: Tensor) -> Tensor:
        x = torch.cat([rep, _per_step(self.target_embedding, target, rep.shape[1])], -1)
        return self.mlp(x).squeeze(-1)


def _per_step(embedding: nn.Embedding, target: Tensor, steps: int) -> Tensor:
    """The target embedding (B, T, E) of one target per row (B,) or one per step (B, T)."""
    if target.dim() == 2:
        return embedding(target)
    return embedding(target)[:, None].expand(-1, steps, -1)


class PolicyNet(nn.Module):
    """LSTM over [F, previous-action embedding, target embedding]; actor (6) and critic."""

    def __init__(self, rep_dim: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.action_embedding = nn.Embedding(NUM_ACTIONS + 1, cfg.action_embed)  # row 6 = none
        self.target_embedding = nn.Embedding(N, cfg.target_embed)
        self.lstm = StackedLSTM(rep_dim + cfg.action_embed + cfg.target_embed, cfg.hidden, cfg.lstm_layers)
        self.actor = nn.Linear(cfg.hidden, NUM_ACTIONS)
        self.critic = nn.Linear(cfg.hidden, 1)
        nn.init.normal_(self.actor.weight, std=0.01)  # near-uniform (or near-prior) start, as pytorch-a3c
        nn.init.zeros_(self.actor.bias)

    def forward(self, rep: Tensor, prev_action: Tensor, target: Tensor, state: tuple[Tensor, Tensor] | None,
                reset: Tensor | None = None):
        tgt = _per_step(self.target_embedding, target, rep.shape[1])
        x = torch.cat([rep, self.action_embedding(prev_action), tgt], -1)  # (B, T, In)
        out, state = self.lstm(x, state, reset)  # (B, T, H)
        return self.actor(out), self.critic(out).squeeze(-1), state
