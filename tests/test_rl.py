"""A3C fine-tuning (rl/): GAE and loss by hand, the batched multi-env loss against per-env
losses, the gradient hand-off, the batched rollout recompute, the flat shared Adam, --init's
strict mapping, and CLI runs (2 workers, resume, worker failure, Ctrl-C)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from rl_reference import RecordingActor, recompute, rollout_loss, single_rollout_loss

from rl.a3c import a3c_loss, batched_a3c_loss, discounted_returns, gae
from rl.config import FinetuneConfig
from rl.rollout import VecActor, policy_rows
from rl.shared_adam import FlatParameters, SharedAdam
from rl.train import model_from_pretrain
from rl.update import LocalModels, update, worker_model
from toolkit.cli import main
from toolkit.cliconfig import read_config
from toolkit.errors import CrgnavError
from toolkit.logs import scalar_tags
from toolkit.models import ModelConfig, build_model
from toolkit.models.checkpoint import load_checkpoint, save_checkpoint
from toolkit.visualize import curve_series

SMALL = dict(hidden=32, d_model=32, ffn_dim=32, bc_hidden=32, precision="fp32")
REPO = Path(__file__).resolve().parents[1]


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


# ---------------------------------------------------------------------- workers' pieces
@pytest.fixture(scope="module")
def ds(synthetic_dataset):
    from toolkit.offline.dataset import open_dataset

    return open_dataset(synthetic_dataset, splits=("train", "val"))


def _actor(model, ds, seed=0, envs=1):
    from toolkit.env import OfflineNavEnv

    return VecActor(model, ds, [OfflineNavEnv(ds, "train", copy_observations=False) for _ in range(envs)], seed)


def _contiguous_loss(model, ds, r, fcfg):
    """The pre-batching reference: one rollout as one row of T + L - 1 frames, ``a3c_loss``."""
    from toolkit.models.inputs import gather

    frames = np.concatenate([r.windows[0], r.windows[1:, -1]])  # (T + L - 1,)
    obs = gather(ds, frames[None], np.array([r.target]))
    state = (torch.zeros(2, 1, model.config.hidden),) * 2 if r.state is None else (r.state[0][:, None],
                                                                                   r.state[1][:, None])
    logits, values, _ = model.policy(model.represent(obs), torch.from_numpy(r.prev_actions)[None], obs.target, state)
    return a3c_loss(logits[0], values[0], torch.from_numpy(r.actions), torch.from_numpy(r.rewards), r.bootstrap,
                    fcfg.gamma, fcfg.tau, fcfg.entropy_beta, fcfg.value_coef), logits[0], values[0]


def test_rollout_recompute_equals_stepwise_acting(ds):
    cfg = ModelConfig.for_dataset(ds, **SMALL)
    model = worker_model(cfg, "fp32")
    with torch.no_grad():
        model.policy_net.actor.bias[5] = -30.0  # never Done: rollouts run their full length
    from toolkit.env import OfflineNavEnv

    actor = RecordingActor(model, ds, [OfflineNavEnv(ds, "train", copy_observations=False) for _ in range(3)], 0)
    first, _ = actor.rollout(4)  # starts at the episodes' start: windows padded with -1
    first_acting = [actor.acting(r) for r in first]
    second, _ = actor.rollout(7)  # starts mid-episode: history before its start, LSTM state carried
    second_acting = [actor.acting(r) for r in second]
    assert len(first) == len(second) == 3 and all(r.num_steps == 4 for r in first)
    assert all((r.windows[0, : cfg.seq_len - 1] == -1).all() for r in first)
    assert all(r.windows.shape == (7, cfg.seq_len) and (r.windows >= 0).all() for r in second)
    assert all(r.state[0].abs().sum() > 0 for r in second)
    for batch, acting in ((first, first_acting), (second, second_acting)):
        logits, values, mask = recompute(model, ds, batch)  # all 3 envs in one pass
        assert mask.all()
        for i, (acted_logits, acted_values) in enumerate(acting):
            assert torch.allclose(logits[i], acted_logits, atol=1e-5), (logits[i] - acted_logits).abs().max()
            assert torch.allclose(values[i], acted_values, atol=1e-5)
        # the bootstrap (one batched pass after the last step) is the next batch's first value
        nxt = [values[0] for _, values in second_acting]
        assert [r.bootstrap for r in first] == pytest.approx([float(v) for v in nxt], abs=1e-5)


def test_evaluation_agent_acts_like_the_training_actor(ds, monkeypatch):
    """The A3C agent that `toolkit evaluate` scores sees what the training actor saw: on the
    actor's own episode (same states, previous actions, LSTM state) its logits match step by
    step, so it would take the same actions."""
    import rl.agent as agent_mod
    from rl.agent import A3CAgent
    from toolkit.env import OfflineNavEnv

    cfg = ModelConfig.for_dataset(ds, **SMALL)
    model = worker_model(cfg, "fp32")
    with torch.no_grad():
        model.policy_net.actor.bias[5] = -30.0  # never Done: one episode through the rollout
    actor = RecordingActor(model, ds, [OfflineNavEnv(ds, "train", copy_observations=False)], 0)
    (r,), _ = actor.rollout(12)
    acting_logits, _ = actor.acting(r)  # (T, 6)
    seen = []

    def replay(logits, acting, generator, allowed):  # record, then take the actor's action
        seen.append(logits.clone())
        return np.array([int(r.actions[len(seen) - 1])])

    monkeypatch.setattr(agent_mod, "choose_actions", replay)
    agent = A3CAgent(model, ds, acting="greedy")
    agent.reset(np.array([r.target]), seed=0)
    history: list[int] = []
    for t in range(r.num_steps):
        history.append(int(r.windows[t, -1]))
        prev = -1 if t == 0 else int(r.actions[t - 1])
        agent.act(np.array([0]), np.array([history[-1]]), np.array([r.target]), np.array([prev]), [history])
    got = torch.cat(seen)  # (T, 6)
    assert torch.allclose(got, acting_logits, atol=1e-5), (got - acting_logits).abs().max()
    assert torch.equal(got.argmax(-1), acting_logits.argmax(-1))


def test_batched_multi_env_loss_equals_sum_of_single_env_losses(ds):
    """Several envs, episodes ending inside the batch (rollouts of unequal lengths, one env
    holding several), truncation: one batched recompute + masked loss == the sum of the
    per-rollout A3C losses, each recomputed alone the pre-batching way; gradients too."""
    from toolkit.env import OfflineNavEnv

    cfg = ModelConfig.for_dataset(ds, **SMALL)
    fcfg = FinetuneConfig()
    model = worker_model(cfg, "fp32")
    with torch.no_grad():
        model.policy_net.actor.bias[5] = -0.5  # Done often: episodes end inside the batch
    envs = [OfflineNavEnv(ds, "train", max_steps=m, copy_observations=False) for m in (3, 100, 100, 5)]
    actor = VecActor(model, ds, envs, seed=1)
    actor.rollout(2)  # the next batch starts mid-episode for some envs
    rollouts, episodes = actor.rollout(8)
    lengths = sorted(r.num_steps for r in rollouts)
    assert len(rollouts) > len(envs) and lengths[0] < lengths[-1], lengths
    assert any(r.truncated for r in rollouts) and any(r.terminated for r in rollouts)
    assert sum(r.terminated or r.truncated for r in rollouts) == len(episodes)
    assert sum(r.num_steps for r in rollouts) == 8 * len(envs)
    assert len(policy_rows(rollouts)) == len(envs)  # the policy pass: one unpadded row per env

    batched = rollout_loss(model, ds, rollouts, fcfg)
    model.zero_grad(set_to_none=True)
    batched.total.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    singles = [_contiguous_loss(model, ds, r, fcfg)[0] for r in rollouts]
    sum(x.total for x in singles).backward()
    assert batched.total.item() == pytest.approx(sum(x.total.item() for x in singles), rel=1e-5)
    assert batched.value.item() == pytest.approx(sum(x.value.item() for x in singles), rel=1e-5)
    assert batched.policy.item() == pytest.approx(sum(x.policy.item() for x in singles), rel=1e-5)
    assert set(grads) == {n for n, p in model.named_parameters() if p.grad is not None}
    for n, p in model.named_parameters():
        if p.grad is not None:
            assert torch.allclose(grads[n], p.grad, rtol=1e-4, atol=1e-6), n
    # and the batched recompute of one rollout alone is the same as its contiguous row
    r = max(rollouts, key=lambda r: r.num_steps)
    assert single_rollout_loss(model, ds, r, fcfg).total.item() == pytest.approx(
        _contiguous_loss(model, ds, r, fcfg)[0].total.item(), rel=1e-5)


def test_flat_parameters_and_shared_adam_state_dict(ds):
    cfg = ModelConfig.for_dataset(ds, **SMALL)
    model = build_model(cfg, seed=0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    flat = FlatParameters(model, share=True)
    assert flat.data.is_shared() and len(list(model.parameters())) > 50
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    assert all(p.data_ptr() >= flat.data.data_ptr() for p in model.parameters())
    with torch.no_grad():
        flat.data.add_(1.0)  # the parameters are views of the flat buffer
    assert torch.equal(model.policy_net.actor.bias, before["policy_net.actor.bias"] + 1)
    opt = SharedAdam(flat, lr=1e-3).share_memory()
    opt.flat.grad = torch.randn_like(opt.flat)
    opt.step()
    sd = opt.state_dict()  # torch.optim.Adam(model.parameters())'s layout
    ref = torch.optim.Adam(model.parameters(), lr=1e-3)
    ref.load_state_dict(sd)
    assert len(sd["state"]) == len(list(model.parameters())) and opt.num_updates() == 1
    other = SharedAdam(FlatParameters(build_model(cfg, seed=1), share=True)).share_memory()
    other.load_state_dict(sd)
    assert other.num_updates() == 1 and other.param_groups[0]["lr"] == 1e-3
    for key in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(other.state[other.flat][key], opt.state[opt.flat][key])
        assert other.state[other.flat][key].is_shared()


def test_gradient_hand_off_equals_update_by_hand(ds):
    cfg = ModelConfig.for_dataset(ds, **SMALL)
    # small max norm: clipping is exercised; chunks of 3 of the 10 windows: the chunked
    # extractor backward (several chunks, one ragged) against the whole recompute by hand
    fcfg = FinetuneConfig(dataset="x", max_grad_norm=1.0, extractor_chunk=3)
    shared = build_model(cfg, seed=0)
    reference = copy.deepcopy(shared)
    optimizer = SharedAdam(FlatParameters(shared, share=True), lr=1e-3).share_memory()
    # torch's fused Adam over one flat copy of the parameters, the layout SharedAdam steps
    # (fused Adam's vectorized body and tail can round one element differently per layout)
    mirror = torch.nn.utils.parameters_to_vector(reference.parameters()).detach().requires_grad_()
    by_hand = torch.optim.Adam([mirror], lr=1e-3, fused=True)
    local = LocalModels(cfg, "fp32", "fp32")
    actor = _actor(local.act, ds, seed=3, envs=2)
    bc_before = {k: v.clone() for k, v in shared.bc_head.state_dict().items()}
    for _ in range(3):  # several updates: a leftover or accumulated grad would show
        local.sync(optimizer.flat.detach())
        assert all(torch.equal(a, b) for a, b in zip(local.train.parameters(), shared.parameters()))
        rollouts, _ = actor.rollout(5)
        stats = update(local, optimizer, ds, rollouts, fcfg)
        loss = rollout_loss(reference, ds, rollouts, fcfg)
        reference.zero_grad(set_to_none=True)
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(reference.parameters(), 1.0)
        assert stats["loss"] == pytest.approx(loss.total.item(), rel=1e-6)
        # the chunked extractor backward gives the whole recompute's gradient (summation order aside)
        # (A3C gives the goal head no gradient: zeros in the flat buffer, None in the reference)
        ref_grad = torch.cat([(torch.zeros_like(p) if p.grad is None else p.grad).flatten()
                              for p in reference.parameters()])
        torch.testing.assert_close(local.flat.grad, ref_grad, rtol=1e-4, atol=1e-6 * float(ref_grad.abs().max()))
        # the hand-off: shared Adam on the handed-off gradient == torch Adam on it, bit for bit
        mirror.grad = local.flat.grad.clone()
        by_hand.step()
        assert torch.equal(optimizer.flat.detach(), mirror.detach())
        with torch.no_grad():
            torch.nn.utils.vector_to_parameters(mirror, reference.parameters())
        for (name, a), b in zip(shared.named_parameters(), reference.parameters()):
            assert torch.equal(a, b), name
    assert optimizer.num_updates() == 3
    # with the behaviour-cloning prior the bc_head is part of the policy, so A3C trains it too
    changed = any(not torch.equal(v, shared.bc_head.state_dict()[k]) for k, v in bc_before.items())
    assert changed == cfg.bc_prior
    # the hand-off binds the local gradient for its one step only: nothing is left to accumulate into
    assert optimizer.flat.grad is None


@pytest.mark.parametrize("precision, tolerance", [("fp32", 1e-5), ("bf16", 3e-2)])
def test_fast_update_equals_reference_update(ds, precision, tolerance):
    """The update's speed paths (acting's F reused, the extractor backward in chunks, the
    LSTM's in-place gradients, the extractor at ``precision``) against the plain fp32 update
    (one graph, one backward): the same loss and flat gradient up to float summation order
    in fp32, within ``tolerance`` (relative, gradient norm) with a bf16 extractor."""
    cfg = ModelConfig.for_dataset(ds, **SMALL)
    fcfg = FinetuneConfig(dataset="x", extractor_chunk=3)
    optimizers = [SharedAdam(FlatParameters(build_model(cfg, seed=0), share=True), lr=1e-3).share_memory()
                  for _ in range(2)]
    fast = LocalModels(cfg, precision, "fp32")
    reference = LocalModels(cfg, precision, "fp32", fast=False)
    assert reference.train.config.precision == "fp32" and not reference.train.policy_net.lstm.grad_in_place
    assert fast.train.config.precision == precision and fast.train.policy_net.lstm.grad_in_place
    actor = _actor(fast.act, ds, seed=3, envs=2)
    for _ in range(2):
        fast.sync(optimizers[0].flat.detach())
        reference.sync(optimizers[1].flat.detach())
        rollouts, _ = actor.rollout(5)
        got = update(fast, optimizers[0], ds, rollouts, fcfg)
        want = update(reference, optimizers[1], ds, rollouts, fcfg)
        assert got["loss"] == pytest.approx(want["loss"], rel=tolerance)
        assert got["grad_norm"] == pytest.approx(want["grad_norm"], rel=tolerance)
        error = float((fast.flat.grad - reference.flat.grad).norm() / reference.flat.grad.norm())
        assert error < tolerance, error


@pytest.mark.parametrize("value_only", [False, True])
def test_frozen_extractor_and_value_warmup_train_only_their_part(ds, value_only):
    cfg = ModelConfig.for_dataset(ds, **SMALL)
    shared = build_model(cfg, seed=0)
    before = {k: v.clone() for k, v in shared.state_dict().items()}
    optimizer = SharedAdam(FlatParameters(shared, share=True), lr=1e-3).share_memory()
    local = LocalModels(cfg, "fp32", "fp32", freeze=True)
    actor = _actor(local.act, ds, seed=3, envs=2)
    for _ in range(2):
        local.sync(optimizer.flat.detach())
        rollouts, _ = actor.rollout(5)
        update(local, optimizer, ds, rollouts, FinetuneConfig(dataset="x"), value_only=value_only)
    after = shared.state_dict()
    for k, v in before.items():
        trained = k.startswith("policy_net.") and not (value_only and k.startswith("policy_net.actor."))
        assert torch.equal(v, after[k]) != trained, k


def test_model_switches_are_the_pretraining_ones():
    """--no-crg & co. are spelled and stored as in toolkit pretrain; only those given override
    the --init checkpoint's architecture."""
    import argparse
    import dataclasses

    from pretrain.train import PretrainConfig
    from rl.train import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = config_from_args(parser.parse_args(["--dataset", "x", "--no-crg", "--no-region"]))
    assert cfg.architecture() == {"crg": False, "region": False}
    assert FinetuneConfig(dataset="x").architecture() == {}
    switches = {"crg", "temporal", "spatial", "region"}
    assert switches <= {f.name for f in dataclasses.fields(PretrainConfig)}
    assert switches <= {f.name for f in dataclasses.fields(FinetuneConfig)}


def test_freeze_needs_init():
    with pytest.raises(CrgnavError, match="--freeze-extractor"):
        FinetuneConfig(dataset="x", freeze_extractor=True).validate()


# ---------------------------------------------------------------------- --init
@pytest.fixture(scope="module")
def pretrained(ds, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pre") / "pretrain.pt"
    save_checkpoint(path, "pretrain", build_model(ModelConfig.for_dataset(ds, seq_len=2), seed=5), ds)
    return path


def test_init_loads_extractor_strictly(ds, pretrained):
    model = model_from_pretrain(str(pretrained), ds, {}, seed=0)
    state = load_checkpoint(pretrained)["model_state"]
    assert model.config.seq_len == 2  # the architecture is the checkpoint's
    for name, value in model.state_dict().items():
        if name.startswith(("extractor.", "bc_head.", "goal_head.")):
            assert torch.equal(value, state[name]), name
    assert any(k.startswith("goal_head.") for k in state)  # the goal head comes along
    assert not torch.equal(model.policy_net.actor.weight, state["policy_net.actor.weight"])


def test_init_mismatch_is_one_line(ds, pretrained, tmp_path, capsys, synthetic_dataset):
    ckpt = load_checkpoint(pretrained)
    key = next(k for k in ckpt["model_state"] if k.startswith("extractor."))
    del ckpt["model_state"][key]
    bad = tmp_path / "bad.pt"
    torch.save(ckpt, bad)
    with pytest.raises(CrgnavError, match="extractor does not fit"):
        model_from_pretrain(str(bad), ds, {}, seed=0)
    for init, extra in ((bad, []), (pretrained, ["--model", "baseline"]), (pretrained, ["--seq-len", "4"])):
        rc = main(["finetune", "--dataset", str(synthetic_dataset), "--init", str(init), "--out",
                   str(tmp_path / "run"), *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("toolkit finetune: error: --init"), err
    assert not (tmp_path / "run" / "last.pt").exists()


# ---------------------------------------------------------------------- CLI runs
def _finetune(args, env=None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toolkit", "finetune", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=120, **kw)


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_two_workers_then_resume_then_evaluate(synthetic_dataset, pretrained, tmp_path, capsys):
    out = tmp_path / "run"
    common = ["--dataset", synthetic_dataset, "--init", pretrained, "--out", out, "--workers", 2,
              "--eval-every", 4, "--eval-episodes", 6, "--log-every", 2, "--num-steps", 8]
    p = _finetune([*common, "--episodes", 8])
    assert p.returncode == 0, p.stderr
    assert {f.name for f in out.iterdir()} >= {"best.pt", "last.pt", "log.jsonl"}
    last = load_checkpoint(out / "last.pt", kind="finetune")
    assert 8 <= last["episodes"] <= 9 and last["steps"] > 0 and last["updates"] > 0
    assert last["finetune_config"]["workers"] == 2 and last["model_config"]["seq_len"] == 2
    saved = FinetuneConfig(**read_config(out / "config.toml", FinetuneConfig))  # what --config reads
    assert dataclasses.asdict(saved) == last["finetune_config"]
    rows = _rows(out)
    val = [r for r in rows if r["kind"] == "val"]
    # the initial validation, and at least one more (validation never blocks the workers, so a
    # fast run may cross several --eval-every marks between two looks of the main process)
    assert val[0]["episodes"] == 0 and val[0]["init"] and len(val) >= 2 and val[-1]["episodes"] >= 8
    train = [r for r in rows if r["kind"] == "train"]
    assert train and {"reward", "success", "length", "loss", "entropy", "sr_avg"} <= set(train[-1])
    assert {s[1] for s in curve_series(rows)["Success rate"]} == {"sr_avg", "sr"}  # what --curves reads
    assert "train/loss" in scalar_tags(train[-1], "train") and "val/sr" in scalar_tags(val[-1], "val")
    # best.pt is the best validation's snapshot: its SR is the highest logged, and it was saved
    # at the last validation that improved on every earlier one
    best = load_checkpoint(out / "best.pt", kind="finetune")
    scored = [r for r in val if "best" in r]
    assert best["val"]["sr"] == best["best_val_sr"] == max(r["sr"] or 0.0 for r in scored)
    assert best["episodes"] == [r for r in scored if r["best"]][-1]["episodes"]

    # the same command again refuses to overwrite the run (fails before spawning: in-process)
    capsys.readouterr()
    assert main(["finetune", *map(str, common), "--episodes", "8"]) == 2
    assert "--resume" in capsys.readouterr().err

    # --resume continues the counters, the optimizer and the log
    p = _finetune([*common, "--episodes", 14, "--resume"])
    assert p.returncode == 0, p.stderr
    resumed = load_checkpoint(out / "last.pt", kind="finetune")
    assert resumed["episodes"] >= 14 and resumed["steps"] > last["steps"]
    assert resumed["updates"] > last["updates"]
    steps = [s["step"] for s in resumed["optimizer_state"]["state"].values()]
    assert max(steps) > max(s["step"] for s in last["optimizer_state"]["state"].values())
    rows2 = _rows(out)
    assert len(rows2) > len(rows) and not any(r.get("init") for r in rows2[len(rows):])

    # the checkpoint is a `toolkit evaluate` agent
    capsys.readouterr()
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--split", "test", "--agent",
                 str(out / "best.pt"), "--runs", "1"]) == 0
    assert "SR" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("how", ["raise", "exit"])
def test_worker_failure_is_reported_and_checkpoint_kept(synthetic_dataset, tmp_path, how):
    out = tmp_path / "run"
    spec = "1:2" if how == "raise" else "1:2:exit"
    p = _finetune(["--dataset", synthetic_dataset, "--out", out, "--workers", 2, "--episodes", 1000,
                   "--eval-every", 1000, "--eval-episodes", 4, "--num-steps", 4],
                  env={"CRGNAV_RL_FAIL": spec})
    assert p.returncode == 1
    lines = [line for line in p.stderr.splitlines() if line.startswith("toolkit finetune: error")]
    assert len(lines) == 1 and "worker 1 died: " in lines[0], p.stderr
    if how == "raise":
        assert "RuntimeError: injected failure" in lines[0]
        assert (out / "worker-1.traceback.txt").exists()
    else:
        assert "exit status 3" in lines[0]
    last = load_checkpoint(out / "last.pt", kind="finetune")  # the step-0 checkpoint, intact
    assert last["episodes"] == 0
    assert not [f for f in out.iterdir() if f.name.startswith(".")]  # no temporary files left


@pytest.mark.slow
def test_ctrl_c_saves_and_exits_130(synthetic_dataset, tmp_path):
    out = tmp_path / "run"
    args = ["--dataset", synthetic_dataset, "--out", out, "--workers", 1, "--episodes", 100000,
            "--eval-every", 100000, "--eval-episodes", 4, "--log-every", 1]
    proc = subprocess.Popen([sys.executable, "-m", "toolkit", "finetune", *map(str, args)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if (out / "log.jsonl").exists() and any(r["kind"] == "train" for r in _rows(out)):
            break
        time.sleep(0.2)
    else:  # no training row in time: a Ctrl-C now would not test saving a trained model
        proc.kill()
        pytest.fail(f"no train row in log.jsonl within 90 s: {proc.communicate()[1][-2000:]}")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted; saved" in err
    last = load_checkpoint(out / "last.pt", kind="finetune")
    assert last["episodes"] >= 1


def _step_once(optimizer) -> None:
    optimizer.flat.grad = torch.ones_like(optimizer.flat)
    optimizer.step()


class _ObservedLock:
    """The optimizer's shared lock, announcing each attempt to take it: the test knows the
    child is at the lock without sleeping."""

    def __init__(self, lock, attempted) -> None:
        self.lock, self.attempted = lock, attempted

    def __enter__(self):
        self.attempted.set()
        self.lock.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.lock.release()


def test_shared_adam_steps_are_serialized_across_processes():
    """Lock-free Adam blows up on sparse gradients (a step between another worker's first- and
    second-moment updates divides by eps), so steps take a lock shared by every worker."""
    import torch.multiprocessing as mp

    from rl.shared_adam import FlatParameters, SharedAdam

    ctx = mp.get_context("spawn")
    model = torch.nn.Linear(3, 2)
    optimizer = SharedAdam(FlatParameters(model, share=True), lr=1e-3).share_memory()
    attempted = ctx.Event()
    optimizer._lock = _ObservedLock(optimizer._lock, attempted)
    before = optimizer.flat.detach().clone()
    with optimizer._lock.lock:  # a step in progress elsewhere
        child = ctx.Process(target=_step_once, args=(optimizer,))
        child.start()
        # the child's step() reached the shared lock (a step that skipped it never gets here)
        assert attempted.wait(timeout=120), "the child's step() never took the optimizer's lock"
        assert torch.equal(optimizer.flat.detach(), before)  # blocked: nothing written yet
    child.join(timeout=60)
    assert child.exitcode == 0
    assert not torch.equal(optimizer.flat.detach(), before) and optimizer.num_updates() == 1


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a3c_learns_in_one_turn_rooms(tmp_path, monkeypatch, precision):
    """From scratch, 8,000 steps of one seeded worker on rooms where a turn or two faces the
    target: the training success rate (moving average over 100 episodes) rises from a random
    policy's ~10 % to 20 % and more. Each numeric path is forced, so the outcome is the same
    on a CPU with AMX-BF16 (``auto`` = bf16) and without it (``auto`` = fp32): both paths
    ended at 27-45 % over seeds 0-2 when the thresholds were set (AMD EPYC, no AMX)."""
    from rl.train import finetune
    from toolkit.testing import ONE_TURN_SCENES, write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path / "one_turn.h5", episodes_per_scene=40, scenes=ONE_TURN_SCENES)
    small_policy = {"hidden": 64, "lstm_layers": 1, "precision": precision}
    architecture = FinetuneConfig.architecture
    monkeypatch.setattr(FinetuneConfig, "architecture", lambda self: {**architecture(self), **small_policy})
    out = tmp_path / "learn"
    cfg = FinetuneConfig(dataset=str(dataset), out=str(out), model="detection", workers=1, lr=3e-3, steps=8000,
                         eval_every=100, seed=0, precision=precision, act_precision=precision)
    assert finetune(cfg) == 0
    train = [r["sr_avg"] for r in _rows(out) if r["kind"] == "train"]
    assert train[0] <= 0.15 and train[-1] >= 0.2 and train[-1] >= train[0] + 0.1, train


def test_ctrl_c_waits_for_a_queue_read_to_finish():
    """A SIGINT during a read of the workers' queue is raised once the read is over (never
    halfway through a message); outside a read at once; after ignore() not at all."""
    from rl.train import DeferredInterrupt

    previous = signal.getsignal(signal.SIGINT)
    with DeferredInterrupt() as interrupt:
        done = []
        with pytest.raises(KeyboardInterrupt), interrupt.reading():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler has run by now, and raised nothing
            done.append("read")
        assert done == ["read"]
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        interrupt.ignore()
        with interrupt.reading():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is previous
