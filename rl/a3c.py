"""GAE and the A3C actor-critic loss: pure functions over one rollout (no model, no env).

The loss is the one of ikostrikov/pytorch-a3c and SAVN, written without the per-step loop
for the gradient terms. For a rollout of T steps with rewards r_t, values V_t and a
bootstrap value V_T (the value of the state after the last step; 0 when the episode
terminated with Done, the critic's value when it was truncated or cut by ``num_steps``)::

    R_t     = r_t + gamma R_{t+1},  R_T = V_T                  (n-step returns)
    delta_t = r_t + gamma V_{t+1} - V_t
    A_t     = sum_k (gamma tau)^k delta_{t+k}                  (GAE; tau = 1: R_t - V_t)
    policy  = -sum_t [log pi(a_t | s_t) A_t + beta H(pi(. | s_t))]
    value   =  sum_t 0.5 (R_t - V_t)^2
    total   =  policy + value_coef * value

Sums over the rollout, not means, as in both codebases (so a longer rollout weighs more).
The advantages are computed from detached values: the critic learns only from ``value``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from rl.config import ENTROPY_BETA, GAMMA, TAU, VALUE_COEF


class LossTerms(NamedTuple):
    total: Tensor  # scalar, what is backpropagated
    policy: Tensor  # scalar, includes the entropy bonus
    value: Tensor  # scalar, sum of 0.5 (R - V)^2 (before value_coef)
    entropy: Tensor  # scalar, mean entropy over the rollout (for logging)


def discounted_returns(rewards: Tensor, bootstrap: Tensor | float, gamma: float = GAMMA) -> Tensor:
    """R_t = r_t + gamma R_{t+1}, R_T = bootstrap. ``rewards`` (T,) -> (T,)."""
    out = torch.empty_like(rewards)
    running = torch.as_tensor(bootstrap, dtype=rewards.dtype)
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def gae(rewards: Tensor, values: Tensor, bootstrap: Tensor | float, gamma: float = GAMMA,
        tau: float = TAU) -> Tensor:
    """Generalized advantage estimates (T,) from rewards (T,), values (T,), bootstrap V_T."""
    values = values.detach()
    nxt = torch.cat([values[1:], torch.as_tensor(bootstrap, dtype=values.dtype, device=values.device).reshape(1)])
    deltas = rewards + gamma * nxt - values  # (T,)
    out = torch.empty_like(deltas)
    running = deltas.new_zeros(())
    for t in range(deltas.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * tau * running
        out[t] = running
    return out


def a3c_loss(logits: Tensor, values: Tensor, actions: Tensor, rewards: Tensor,
             bootstrap: Tensor | float, gamma: float = GAMMA, tau: float = TAU,
             entropy_beta: float = ENTROPY_BETA, value_coef: float = VALUE_COEF) -> LossTerms:
    """The actor-critic loss of one rollout.

    logits (T, A), values (T,) (both with gradients), actions (T,) int64, rewards (T,),
    bootstrap: V_T as a float or 0-d tensor (detached; 0 after a terminal step).
    """
    bootstrap = torch.as_tensor(bootstrap, dtype=values.dtype, device=values.device).detach()
    log_probs = torch.log_softmax(logits, -1)  # (T, A)
    entropy = -(log_probs.exp() * log_probs).sum(-1)  # (T,)
    chosen = log_probs.gather(1, actions.long()[:, None]).squeeze(1)  # (T,)
    advantages = gae(rewards, values, bootstrap, gamma, tau)  # (T,), no gradient
    returns = discounted_returns(rewards, bootstrap, gamma)  # (T,)
    policy_loss = -(chosen * advantages + entropy_beta * entropy).sum()
    value_loss = (0.5 * (returns - values).square()).sum()
    total = policy_loss + value_coef * value_loss
    return LossTerms(total, policy_loss, value_loss, entropy.mean().detach())


def batched_a3c_loss(logits: Tensor, values: Tensor, actions: Tensor, rewards: Tensor, mask: Tensor,
                     bootstrap: Tensor, gamma: float = GAMMA, tau: float = TAU,
                     entropy_beta: float = ENTROPY_BETA, value_coef: float = VALUE_COEF) -> LossTerms:
    """The sum of :func:`a3c_loss` over S rollouts padded to one length T, vectorized.

    logits (S, T, A), values (S, T) (with gradients), actions (S, T) int64, rewards (S, T),
    mask (S, T) bool: True on each rollout's first T_s steps (a prefix), bootstrap (S,):
    V_{T_s} of each rollout (0 after a terminal step). Padding contributes nothing (not even
    a gradient); ``entropy`` is the mean over the real steps.
    """
    s, t = rewards.shape
    values_d = values.detach()
    bootstrap = bootstrap.to(values.dtype).detach()
    maskf = mask.to(values.dtype)
    last = torch.arange(t, device=mask.device) == (mask.sum(1) - 1)[:, None]  # (S, T): each rollout's last step
    nxt = torch.cat([values_d[:, 1:], values_d.new_zeros(s, 1)], 1)
    nxt = torch.where(last, bootstrap[:, None], nxt)  # V_{t+1}, the bootstrap after the last step
    deltas = (rewards + gamma * nxt - values_d) * maskf  # (S, T)
    advantages = torch.empty_like(deltas)
    returns = torch.empty_like(deltas)
    run_adv = deltas.new_zeros(s)
    run_ret = bootstrap.clone()
    for k in range(t - 1, -1, -1):  # T (<= num_steps) vector steps over all S rollouts
        m = mask[:, k]
        run_adv = torch.where(m, deltas[:, k] + gamma * tau * run_adv, run_adv)
        run_ret = torch.where(m, rewards[:, k] + gamma * run_ret, run_ret)
        advantages[:, k] = run_adv
        returns[:, k] = run_ret
    log_probs = torch.log_softmax(logits, -1)  # (S, T, A)
    entropy = -(log_probs.exp() * log_probs).sum(-1)  # (S, T)
    chosen = log_probs.gather(2, actions.long()[..., None]).squeeze(2)  # (S, T)
    policy_loss = -((chosen * advantages + entropy_beta * entropy) * maskf).sum()
    value_loss = (0.5 * (returns - values).square() * maskf).sum()
    total = policy_loss + value_coef * value_loss
    return LossTerms(total, policy_loss, value_loss, ((entropy * maskf).sum() / maskf.sum()).detach())
