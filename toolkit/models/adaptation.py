"""Self-adaptation within an episode: the fast weights of a model kind that adapts (SAVN,
:mod:`toolkit.models.savn`).

The hook is two attributes of the extractor:

- ``adaptation``: an :class:`Adaptation` (every k steps an inner step, at most ``steps`` of
  them per episode, SGD at ``lr``);
- ``interaction_loss``: an ``nn.Module`` from the rows (B, k, H + 6) of the last k steps,
  each ``[h, pi]`` (the last LSTM layer's hidden state after the step, the action
  distribution), to a loss per episode (B,). Its parameters are never adapted.

:func:`adaptation` is what the rest of crgnav asks: :class:`toolkit.policy.SelfAdaptingPolicy`
(evaluation, validation, any observation loop) and :mod:`rl.meta` (A3C's meta-update) play a
model that has it with one :class:`EpisodeWeights` per episode; every other kind is played as
before.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import torch
from torch import Tensor
from torch.func import functional_call

from toolkit.models.inputs import Observations


class Adaptation(NamedTuple):
    every: int  # k: an inner step after every k steps
    steps: int  # at most this many inner steps per episode
    lr: float  # the inner SGD step size
    second_order: bool  # training differentiates through the inner gradients
    row_dim: int  # H + 6: the width of a row the interaction loss reads


def adaptation(model) -> Adaptation | None:
    """The model's :class:`Adaptation`, None for a kind that does not adapt."""
    return getattr(model.extractor, "adaptation", None)


def meta_learned_parameters(model) -> set[int]:
    """Ids of the parameters that only A3C's meta-objective trains: the interaction loss of a
    kind that adapts (pretraining gives it no gradient), empty for every other kind. A3C with
    ``--freeze-extractor`` keeps them learning beside the policy: frozen, the inner steps
    would follow the gradient of a loss left at its initialization."""
    if adaptation(model) is None:
        return set()
    return {id(p) for p in model.extractor.interaction_loss.parameters()}


class EpisodeWeights:
    """One episode's fast weights, its LSTM state and the rows of its steps since the last
    inner step; acts one step at a time (batch 1) through ``torch.func.functional_call``, so
    the model's own parameters are never written.

    ``meta``: training (:mod:`rl.meta`): the fast weights stay functions of the shared ones
    (second order: through the inner gradients too), so the episode's A3C loss can be
    differentiated into the shared weights and the interaction loss. Otherwise (evaluation)
    each inner step starts a fresh graph, and steps after the last inner step build none.
    """

    def __init__(self, model, meta: bool = False) -> None:
        self.model = model
        self.spec = adaptation(model)
        self.meta = meta
        fixed = {id(p) for p in model.extractor.interaction_loss.parameters()}
        self.weights: dict[str, Tensor] = {n: p for n, p in model.named_parameters()
                                           if p.requires_grad and id(p) not in fixed}
        self.state: tuple[Tensor, Tensor] | None = None  # None: the zero state
        self.rows: list[Tensor] = []  # (1, H + 6) per step since the last inner step
        self.inner_steps = 0

    @property
    def adapting(self) -> bool:
        return self.inner_steps < self.spec.steps

    def fork(self) -> EpisodeWeights:
        """A copy that steps on without changing this one (a policy's state is left as it was
        passed in): the tensors are shared, since a step replaces them rather than writing them."""
        other = copy.copy(self)
        other.rows = list(self.rows)
        return other

    def step(self, obs: Observations, prev_action: Tensor) -> tuple[Tensor, Tensor]:
        """Logits (1, 6) and value (1,) of one step, taken after an inner step when k steps
        have passed since the last one (so an episode that ends at a k-th step takes none, as
        in SAVN). ``obs`` holds one window (1, L, ...), ``prev_action`` (1, 1)."""
        if len(self.rows) == self.spec.every:
            self.adapt()
        with torch.set_grad_enabled(self.meta or self.adapting):
            logits, value, state = functional_call(self.model, self.weights, (obs, prev_action, self.state))
        self.state = state
        if self.adapting:
            self.rows.append(torch.cat([state[0][-1], torch.softmax(logits[:, 0], -1)], -1))  # (1, H + 6)
        return logits[:, 0], value[:, 0]

    def value(self, obs: Observations, prev_action: Tensor) -> Tensor:
        """V (1,) of a state after the last step (a bootstrap), without a graph or a record."""
        with torch.no_grad():
            return functional_call(self.model, self.weights, (obs, prev_action, self.state))[1][:, 0]

    def adapt(self) -> None:
        """theta <- theta - lr * d interaction_loss(rows) / d theta, on the last k rows."""
        loss = self.model.extractor.interaction_loss(torch.stack(self.rows, 1)).sum()  # rows (1, k, H + 6)
        names = list(self.weights)
        graph = self.meta and self.spec.second_order
        # the graph is retained while a row holds it: a fork may take this inner step on the same rows
        grads = torch.autograd.grad(loss, [self.weights[n] for n in names], create_graph=graph,
                                    retain_graph=True, allow_unused=True)
        lr = self.spec.lr
        new = {n: w if g is None else w - lr * g for (n, w), g in zip(self.weights.items(), grads, strict=True)}
        if not self.meta:  # evaluation: the next inner step differentiates these alone
            new = {n: w.detach().requires_grad_() for n, w in new.items()}
            self.state = (self.state[0].detach(), self.state[1].detach())
        self.weights = new
        self.rows = []
        self.inner_steps += 1
