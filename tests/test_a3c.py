"""The A3C loss (rl/a3c.py): GAE, returns and the actor-critic loss by hand, and the batched
multi-rollout loss against per-rollout losses."""

from __future__ import annotations

import math

import pytest
import torch

from rl.a3c import a3c_loss, batched_a3c_loss, discounted_returns, gae


# ---------------------------------------------------------------------- GAE and loss
def test_gae_and_returns_by_hand():
    r = torch.tensor([1.0, 0.0, 2.0])
    v = torch.tensor([0.5, 0.2, 0.1])
    # deltas: 1 + .9*.2 - .5 = .68; 0 + .9*.1 - .2 = -.11; 2 + .9*.3 - .1 = 2.17
    a = gae(r, v, 0.3, gamma=0.9, tau=0.5)
    assert torch.allclose(a, torch.tensor([0.68 + 0.45 * 0.8665, -0.11 + 0.45 * 2.17, 2.17]))
    ret = discounted_returns(r, 0.3, gamma=0.9)
    assert torch.allclose(ret, torch.tensor([2.8387, 2.043, 2.27]))
    # tau = 1: GAE is the n-step return minus the value
    assert torch.allclose(gae(r, v, 0.3, gamma=0.9, tau=1.0), ret - v)
    # terminal: bootstrap 0
    assert torch.allclose(discounted_returns(r, 0.0, gamma=0.9), torch.tensor([2.62, 1.8, 2.0]))


def test_a3c_loss_by_hand():
    logits = torch.zeros(2, 6, requires_grad=True)  # uniform: log p = -log 6, H = log 6
    values = torch.tensor([1.0, 2.0], requires_grad=True)
    actions = torch.tensor([0, 5])
    rewards = torch.tensor([-0.01, 5.0])
    terms = a3c_loss(logits, values, actions, rewards, 0.0)  # Done at the end: terminal
    # R = [-0.01 + .99 * 5, 5] = [4.94, 5]; A = R - V = [3.94, 3.0] (tau = 1)
    log6 = math.log(6)
    policy = log6 * (3.94 + 3.0) - 2 * 0.01 * log6
    value = 0.5 * (3.94**2 + 3.0**2)
    assert terms.policy.item() == pytest.approx(policy, rel=1e-6)
    assert terms.value.item() == pytest.approx(value, rel=1e-6)
    assert terms.total.item() == pytest.approx(policy + 0.5 * value, rel=1e-6)
    assert terms.entropy.item() == pytest.approx(log6, rel=1e-6)
    terms.total.backward()
    # the critic learns only from the value loss (advantages are detached)
    assert torch.allclose(values.grad, -0.5 * torch.tensor([3.94, 3.0]))
    # truncated: bootstrap with V_T = 2 -> R = [-0.01 + .99 * (5 + .99 * 2), 5 + .99 * 2]
    t = a3c_loss(logits.detach(), values.detach(), actions, rewards, 2.0)
    r1 = 5 + 0.99 * 2
    assert t.value.item() == pytest.approx(0.5 * ((-0.01 + 0.99 * r1 - 1) ** 2 + (r1 - 2) ** 2), rel=1e-6)


def test_batched_loss_equals_sum_of_per_rollout_losses():
    g = torch.Generator().manual_seed(0)
    lengths, t = [5, 1, 3, 5], 5
    mask = torch.arange(t)[None] < torch.tensor(lengths)[:, None]
    logits = torch.randn(4, t, 6, generator=g, requires_grad=True)
    values = torch.randn(4, t, generator=g, requires_grad=True)
    actions = torch.randint(0, 6, (4, t), generator=g)
    rewards = torch.randn(4, t, generator=g)
    bootstrap = torch.tensor([0.0, 1.5, -0.3, 0.0])
    # padding holds garbage: it must not matter
    batched = batched_a3c_loss(logits, values, actions, rewards.masked_fill(~mask, 99.0), mask, bootstrap,
                               gamma=0.9, tau=0.7)
    batched.total.backward()
    grads = (logits.grad.clone(), values.grad.clone())
    logits.grad = values.grad = None
    terms = [a3c_loss(logits[i, :n], values[i, :n], actions[i, :n], rewards[i, :n], bootstrap[i], gamma=0.9,
                      tau=0.7) for i, n in enumerate(lengths)]
    total = sum(x.total for x in terms)
    total.backward()
    assert batched.total.item() == pytest.approx(total.item(), rel=1e-6)
    assert batched.policy.item() == pytest.approx(sum(x.policy.item() for x in terms), rel=1e-6)
    assert batched.value.item() == pytest.approx(sum(x.value.item() for x in terms), rel=1e-6)
    assert torch.allclose(grads[0], logits.grad, atol=1e-6) and torch.allclose(grads[1], values.grad, atol=1e-6)
    assert (grads[0][~mask] == 0).all() and (grads[1][~mask] == 0).all()
