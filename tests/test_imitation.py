"""The imitation recipe: optimal-action sets and their loss, the goal head, DAgger's labels and
its resume, the target token, legacy checkpoint configs."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pretrain.config import PretrainConfig
from pretrain.dagger import beta_for_round, dagger_samples
from pretrain.losses import action_loss, sample_loss
from pretrain.train import pretrain
from pretrain.trajectories import make_samples
from toolkit.constants import DONE, NUM_ACTIONS, NUM_MOVEMENT_ACTIONS, TRAIN_MAX_STEPS
from toolkit.io import load_torch
from toolkit.models import ModelConfig, build_model
from toolkit.offline.expert import optimal_action_sets, optimal_actions
from toolkit.testing import small_pretrain_config


def tiny(dataset, out, **kw) -> PretrainConfig:
    return small_pretrain_config(dataset, out, **{"dagger_episodes": 8, **kw})


def tiny_model(dataset, **kw):
    return build_model(ModelConfig.for_dataset(dataset, seq_len=2, layers=1, heads=2, precision="fp32", **kw), seed=0)


# ---------------------------------------------------------------------- optimal sets
def test_optimal_sets_hold_every_distance_decreasing_action(synthetic):
    states = np.arange(synthetic.num_states)
    for target in range(3):
        reachable = states[synthetic.distance[states, target] >= 1]
        sets = optimal_action_sets(synthetic, reachable, target)
        expert = optimal_actions(synthetic, reachable, np.full(len(reachable), target))
        assert sets[np.arange(len(reachable)), expert].all()  # the expert's choice is in its set
        assert sets.any(1).all()
        d = synthetic.distance[reachable, target]
        nxt = synthetic.distance[synthetic.transitions[reachable, :NUM_MOVEMENT_ACTIONS], target]
        goal = synthetic.goal[reachable, target]
        np.testing.assert_array_equal(sets[:, DONE], goal)
        np.testing.assert_array_equal(sets[:, :NUM_MOVEMENT_ACTIONS], (nxt == (d - 1)[:, None]) & ~goal[:, None])
    ties = optimal_action_sets(synthetic, states[synthetic.distance[:, 0] >= 1], 0).sum(1) > 1
    assert ties.any()  # the synthetic rooms have ties, so the set loss is exercised


def test_optimal_set_loss():
    logits = torch.tensor([[2.0, 1.0, 0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 3.0, 0.0, 0.0, 0.0]])
    labels = torch.tensor([0, 2])
    single = torch.zeros(2, NUM_ACTIONS, dtype=torch.bool)
    single[0, 0] = single[1, 2] = True
    # one optimal action: the cross-entropy
    torch.testing.assert_close(action_loss(logits, single, labels, "optimal-set"),
                               torch.nn.functional.cross_entropy(logits, labels))
    both = single.clone()
    both[0, 1] = True
    p = logits.softmax(-1)
    want = -(torch.log(p[0, 0] + p[0, 1]) + torch.log(p[1, 2])) / 2
    torch.testing.assert_close(action_loss(logits, both, labels, "optimal-set"), want)
    assert action_loss(logits, both, labels, "expert") > want  # the tie is not a mistake any more


# ---------------------------------------------------------------------- goal head
def test_goal_head_is_trained_by_the_goal_loss(synthetic, tmp_path):
    samples = make_samples(synthetic, "train", 12, 2, [0, 0])
    mb = np.arange(min(16, len(samples)))
    model = tiny_model(synthetic)
    cfg = tiny(synthetic.path, tmp_path)
    total, act = sample_loss(model, synthetic, samples, mb, cfg.loss, cfg.goal_weight)
    assert total > act  # the goal BCE is added
    total.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.goal_head.parameters())
    model.zero_grad(set_to_none=True)
    total, act = sample_loss(model, synthetic, samples, mb, cfg.loss, 0.0)
    assert total == act
    total.backward()
    assert all(p.grad is None for p in model.goal_head.parameters())
    assert not hasattr(tiny_model(synthetic, goal_head=False), "goal_head")


def test_legacy_configs_have_no_new_switches():
    old = ModelConfig().to_dict()
    del old["goal_head"], old["target_token"]
    cfg = ModelConfig.from_dict(old)
    assert not cfg.goal_head and not cfg.target_token


def test_target_token_is_the_target_nodes_token(synthetic):
    from toolkit.models.extractor import target_rows
    from toolkit.models.inputs import gather

    x = torch.randn(3, 2, 22, 5)
    rows = target_rows(x, torch.tensor([0, 7, 21]))
    torch.testing.assert_close(rows[1], x[1, :, 7])
    model = tiny_model(synthetic).eval()
    plain = tiny_model(synthetic, target_token=False)
    assert model.rep_dim == plain.rep_dim + model.config.d_model
    # the target's own detection reaches F through the token: change only that row
    ids = np.array([[0, 1]])
    target = int(np.flatnonzero(synthetic.present[1])[0]) if synthetic.present[1].any() else 0
    obs = gather(synthetic, ids, np.array([target]))
    moved = obs._replace(nodes=obs.nodes.clone())
    moved.nodes[0, -1, target, 0] += 0.5
    with torch.inference_mode():
        a, b = model.represent(obs), model.represent(moved)
    d = model.config.d_model
    if obs.present[0, -1, target]:
        assert not torch.allclose(a[..., -d:], b[..., -d:])


# ---------------------------------------------------------------------- DAgger
@pytest.mark.parametrize("beta", [0.0, 0.5])
def test_dagger_labels_are_the_experts_action(synthetic, beta):
    model = tiny_model(synthetic)
    s = dagger_samples(model, synthetic, 20, 2, beta, [0, 3, 1])
    assert len(s) > 20
    np.testing.assert_array_equal(s.labels, optimal_actions(synthetic, s.windows[:, -1], s.targets))
    _, counts = np.unique(s.episode, return_counts=True)
    assert counts.max() <= TRAIN_MAX_STEPS
    # windows follow each episode's own history: the previous frame is the last window's
    same = s.episode[1:] == s.episode[:-1]
    np.testing.assert_array_equal(s.windows[1:][same, 0], s.windows[:-1][same, -1])
    assert (s.windows[~np.r_[False, same], 0] == -1).all()  # an episode starts padded
    again = dagger_samples(model, synthetic, 20, 2, beta, [0, 3, 1])
    np.testing.assert_array_equal(s.windows, again.windows)  # seeded


def test_dagger_with_beta_one_follows_the_expert(synthetic):
    s = dagger_samples(tiny_model(synthetic), synthetic, 10, 2, 1.0, [0, 3, 1])
    d = synthetic.distance[s.windows[:, -1], s.targets]
    same = s.episode[1:] == s.episode[:-1]
    np.testing.assert_array_equal(d[1:][same], d[:-1][same] - 1)  # an optimal path
    assert (s.labels[np.r_[~same, True]] == DONE).all()  # each ends with Done at a goal


def test_beta_decays():
    assert [beta_for_round(r, 0.5) for r in (1, 2, 3)] == [0.5, 0.25, 0.125]


@pytest.mark.slow
@pytest.mark.parametrize("replay", [1000.0, 0.5])
def test_dagger_run_and_resume(synthetic_dataset, tmp_path, replay):
    cfg = tiny(synthetic_dataset, tmp_path / "whole", dagger=2, dagger_replay=replay, dagger_epochs=2)
    results = pretrain(cfg, progress=False)
    log = [json.loads(line) for line in (tmp_path / "whole" / "log.jsonl").read_text().splitlines()]
    assert [r["round"] for r in log] == [0, 1, 1, 2, 2]
    if replay > 1:  # every round trains on the whole aggregate
        assert log[0]["train_samples"] < log[1]["train_samples"] < log[3]["train_samples"]
        assert results["train_samples"] == log[-1]["train_samples"]
    else:  # the round's new samples and half as many earlier ones
        sizes = load_torch(tmp_path / "whole" / "last.pt")["dagger_round_sizes"]
        assert [log[1]["train_samples"], log[3]["train_samples"]] == [round(1.5 * n) for n in sizes]
        assert results["train_samples"] == log[0]["train_samples"] + sum(sizes)
    # interrupted after the expert round and again inside DAgger: the same weights
    part = replace(cfg, out=str(tmp_path / "part"))
    assert pretrain(part, progress=False, stop_after=1)["interrupted_after"] == 1
    assert pretrain(replace(part, resume=True), progress=False, stop_after=2)["interrupted_after"] == 2
    assert load_torch(tmp_path / "part" / "last.pt")["dagger_rounds_collected"] == 1  # inside round 1
    pretrain(replace(part, resume=True), progress=False)
    whole = load_torch(tmp_path / "whole" / "last.pt")
    resumed = load_torch(tmp_path / "part" / "last.pt")
    for k in whole["model_state"]:
        torch.testing.assert_close(whole["model_state"][k], resumed["model_state"][k], rtol=0, atol=0, msg=k)
    for k in whole["dagger_samples"]:
        torch.testing.assert_close(whole["dagger_samples"][k], resumed["dagger_samples"][k], rtol=0, atol=0)


# ---------------------------------------------------------------------- action feedback
def test_stalled_frames_mark_repeated_states():
    from toolkit.models.inputs import stalled_frames

    ids = np.array([[-1, -1, 5, 5], [3, 4, 4, 7], [2, 2, 2, 2]])
    np.testing.assert_array_equal(stalled_frames(ids), [[0, 0, 0, 1], [0, 0, 1, 0], [0, 1, 1, 1]])


def test_action_feedback_reaches_the_representation(synthetic):
    from toolkit.models.inputs import gather

    model = tiny_model(synthetic, action_feedback=True).eval()
    assert model.rep_dim == tiny_model(synthetic).rep_dim + model.config.action_embed
    moved, stuck = gather(synthetic, np.array([[0, 1]]), np.array([0])), gather(synthetic, np.array([[1, 1]]), np.array([0]))
    assert not moved.stalled[0, -1] and stuck.stalled[0, -1]
    with torch.inference_mode():
        a, b = model.represent(moved), model.represent(stuck)
    e = model.config.action_embed
    torch.testing.assert_close(a[..., -e:], model.feedback_embedding.weight[0].expand_as(a[..., -e:]))
    torch.testing.assert_close(b[..., -e:], model.feedback_embedding.weight[1].expand_as(b[..., -e:]))


def test_a_replay_round_holds_its_new_samples_and_distinct_earlier_ones():
    from pretrain.train import round_samples
    from pretrain.trajectories import Samples

    n = 50
    aggregate = Samples(windows=np.arange(n)[:, None].repeat(2, 1), targets=np.zeros(n, np.int64),
                        labels=np.arange(n) % 6, episode=np.arange(n))
    cfg = tiny("x", "y", dagger_replay=2.0)
    chosen = round_samples(aggregate, 40, 1, cfg)  # 10 new samples, 20 of the 40 earlier ones
    rows = chosen.episode
    assert len(rows) == 30 and set(range(40, 50)) <= set(rows.tolist())
    old = rows[rows < 40]
    assert len(old) == 20 and len(set(old.tolist())) == 20
    np.testing.assert_array_equal(chosen.windows[:, 0], rows)  # rows stay whole
    np.testing.assert_array_equal(round_samples(aggregate, 40, 1, cfg).episode, rows)  # seeded
    whole = round_samples(aggregate, 40, 1, replace(cfg, dagger_replay=1000.0))
    np.testing.assert_array_equal(whole.episode, aggregate.episode)  # a large ratio: the aggregate
    np.testing.assert_array_equal(round_samples(aggregate, 5, 1, cfg).episode, aggregate.episode)
    assert round_samples(aggregate, 40, 0, cfg) is aggregate  # the expert round: every sample
