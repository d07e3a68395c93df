"""SAVN (toolkit/models/savn.py, toolkit/models/adaptation.py, rl/meta.py): shapes; the inner
loop changes an episode's fast weights, never the shared ones, and the next episode starts
from the shared ones again; the interaction loss learns from the meta-objective (second order
only); a meta-update hands the shared Adam a gradient for every part; the observation-level
policy (toolkit.policy.SelfAdaptingPolicy) plays as SAVN by state id and restarts rows' fast
weights at episode_start; a smoke-scale run of its recipe."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from toolkit.agents import A3CAgent, NeuralAgent, PolicyAgent, load_agent, policy_agent
from toolkit.constants import NUM_ACTIONS
from toolkit.env import OfflineNavEnv, state_observations
from toolkit.errors import CrgnavError
from toolkit.evaluate import evaluate_agent, play_episodes, split_episodes
from toolkit.models import ModelConfig, build_model
from toolkit.models.adaptation import EpisodeWeights, adaptation
from toolkit.models.inputs import Observations, gather
from toolkit.models.savn import InteractionLoss
from toolkit.policy import A3CPolicy, Policy, SelfAdaptingPolicy
from toolkit.testing import small_model, write_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from test_models import make_obs  # noqa: E402
from test_policy import _Trace, played_alike  # noqa: E402

SMALL = dict(feature_channels=16, feature_hw=(2, 3), appearance_dim=8, hidden=32, bc_hidden=32, precision="fp32",
             variant="savn", seq_len=1, lstm_layers=1, bc_prior=False, goal_head=False)
FAST = ("channels=8", "every=2", "inner_steps=2", "inner_lr=0.5")  # big steps: changes are plain to see


def savn(*options: str, **kw):
    return build_model(ModelConfig(**{**SMALL, **kw}, options=options), seed=0)


def shared_copy(model) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def play(weights: EpisodeWeights, steps: int, seed: int = 0):
    """``steps`` steps of one episode on random observations: the logits (steps, 6), values."""
    out = [weights.step(make_obs(weights.model.config, 1, 1, seed=seed + t), torch.tensor([[NUM_ACTIONS]]))
           for t in range(steps)]
    return torch.cat([o[0] for o in out]), torch.cat([o[1] for o in out])


def test_shapes_and_the_interaction_loss():
    model = savn(*FAST)
    assert adaptation(model) == (2, 2, 0.5, True, 32 + NUM_ACTIONS)
    obs = make_obs(model.config, 2, 3)
    rep = model.represent(obs)
    assert rep.shape == (2, 3, 8 * 2 * 3)  # WE's F: K x h x w
    logits, value, _ = model.policy(rep, torch.full((2, 3), NUM_ACTIONS), obs.target)
    assert logits.shape == (2, 3, NUM_ACTIONS) and value.shape == (2, 3)
    loss = InteractionLoss(steps=6, channels=10)
    rows = torch.randn(4, 6, 38)  # (B, k, H + 6)
    out = loss(rows)
    assert out.shape == (4,) and (out >= 0).all()
    assert [tuple(p.shape) for p in loss.parameters()] == [(10, 6, 2), (10,), (1, 10, 2), (1,)]
    assert build_model(ModelConfig(**{**SMALL, "variant": "we"})).extractor.__dict__.get("adaptation") is None


def test_the_inner_loop_changes_an_episodes_weights_and_not_the_shared_ones():
    model = savn(*FAST)
    shared = shared_copy(model)
    first = EpisodeWeights(model)
    play(first, 1)
    assert first.inner_steps == 0 and all(w is dict(model.named_parameters())[n] for n, w in first.weights.items())
    play(first, 5, seed=1)  # inner steps before steps 3 and 5, then no more (inner_steps=2)
    assert first.inner_steps == 2
    moved = [n for n, w in first.weights.items() if not torch.equal(w.detach(), shared[n])]
    assert "extractor.image.weight" in moved and "policy_net.actor.weight" in moved
    assert not any(n.startswith("extractor.interaction_loss.") for n in first.weights)  # never adapted
    assert all(torch.equal(p, shared[n]) for n, p in model.named_parameters())  # the shared weights untouched
    assert all(p.grad is None for p in model.parameters())
    # the next episode starts from the shared weights, and acts as the first did before adapting
    second = EpisodeWeights(model)
    assert all(torch.equal(w, shared[n]) for n, w in second.weights.items()) and second.inner_steps == 0
    again, adapted = EpisodeWeights(model), EpisodeWeights(model)
    play(adapted, 3)
    assert adapted.inner_steps == 1
    obs = make_obs(model.config, 1, 1, seed=9)
    prev = torch.tensor([[NUM_ACTIONS]])
    fresh = again.step(obs, prev)[0]
    assert torch.equal(fresh, EpisodeWeights(model).step(obs, prev)[0])
    adapted.state = None  # the same input and state: only the weights differ
    assert not torch.allclose(adapted.step(obs, prev)[0], fresh)


@pytest.mark.parametrize("second_order", [True, False])
def test_the_interaction_loss_learns_from_the_meta_objective(second_order):
    model = savn(*FAST, f"second_order={str(second_order).lower()}")
    logits, values = play(EpisodeWeights(model, meta=True), 6)
    (torch.log_softmax(logits, -1)[:, 0].sum() + values.square().sum()).backward()  # an A3C-like loss after the inner steps
    grads = {n: p.grad for n, p in model.extractor.interaction_loss.named_parameters()}
    if second_order:  # through the inner gradients: every parameter of the loss gets one
        assert all(g is not None and g.abs().sum() > 0 for g in grads.values()), grads
    else:  # first-order MAML: the inner gradients are constants, the loss cannot learn
        assert all(g is None or not g.any() for g in grads.values())
    assert model.extractor.image.weight.grad.abs().sum() > 0  # the shared weights' meta-gradient


def meta_update(synthetic, freeze: bool = False):
    """One A3C meta-update of a small SAVN (inner steps every step) on two 4-step episodes:
    the local models, what the shared Adam is handed (the flat gradient), the stats, the
    episodes and the per-step counter calls."""
    from rl.config import FinetuneConfig
    from rl.meta import MetaLearner
    from rl.update import LocalModels
    from toolkit.env import OfflineNavEnv

    dims = ("feature_channels", "feature_hw", "appearance_dim")
    every_step = ("channels=8", "every=1", "inner_steps=2", "inner_lr=0.5")
    cfg = ModelConfig.for_dataset(synthetic, **{k: v for k, v in SMALL.items() if k not in dims}, options=every_step)

    class Handoff:  # the shared Adam's side of the hand-off: what it is given
        def step_with(self, grad):
            self.grad = grad.clone()

    optimizer = Handoff()
    local = LocalModels(cfg, "fp32", "fp32", freeze=freeze)
    envs = [OfflineNavEnv(synthetic, "train", copy_observations=False, max_steps=4) for _ in range(2)]
    calls = []
    stats, episodes = MetaLearner(local, synthetic, envs, seed=0).update(
        optimizer, FinetuneConfig(dataset="x"), lambda e, s: calls.append((e, s)) or False)
    return local, optimizer.grad, stats, episodes, calls


def gradient_of(local, grad, p):
    start = (p.data_ptr() - local.flat.data.data_ptr()) // p.element_size()
    return grad[start : start + p.numel()]


def test_a_meta_update_hands_over_the_gradient_of_every_part(synthetic):
    local, grad, stats, episodes, calls = meta_update(synthetic)
    assert stats["rollouts"] == 2 == len(episodes) and stats["steps"] == sum(e["length"] for e in episodes)
    assert sum(s for _, s in calls) == stats["steps"] and sum(e for e, _ in calls) == 2
    # before every step but the first, twice at most: none after an episode's last step
    assert stats["inner_steps"] == sum(min(e["length"] - 1, 2) for e in episodes) > 0
    for name, p in local.train.named_parameters():  # the meta-gradient reaches them, the interaction loss included
        if name.startswith(("extractor.", "policy_net.lstm", "policy_net.actor")):
            assert gradient_of(local, grad, p).abs().sum() > 0, name


def test_a_frozen_extractor_keeps_the_interaction_loss_learning(synthetic):
    """The recipe's A3C (--freeze-extractor) trains the policy and the interaction loss, which
    nothing before A3C trains; every other extractor weight gets no meta-gradient."""
    local, grad, *_ = meta_update(synthetic, freeze=True)
    moved = {".".join(name.split(".")[:2]) for name, p in local.train.named_parameters()
             if gradient_of(local, grad, p).abs().sum() > 0}
    assert {"extractor.interaction_loss", "policy_net.lstm", "policy_net.actor"} <= moved
    assert {m for m in moved if m.startswith("extractor.")} == {"extractor.interaction_loss"}


# ---------------------------------------------------------------------- the policy (toolkit.policy)
class StateIdSAVN(NeuralAgent):
    """The reference the policy must equal: SAVN played by state id, the dataset's windows
    (gather), each episode with fast weights of its own, stepped alone."""

    def begin(self, episodes):
        self.episodes = [EpisodeWeights(self.model) for _ in range(episodes)]

    def logits(self, rows, windows, targets, prev_actions):
        out = []
        with torch.inference_mode(False):  # the inner steps differentiate the steps' outputs
            obs = gather(self.dataset, windows, targets)  # (b, L, ...)
            for i, row in enumerate(rows.tolist()):
                prev = torch.tensor([[NUM_ACTIONS if prev_actions[i] < 0 else prev_actions[i]]])
                one = Observations(*(None if x is None else x[i : i + 1] for x in obs))
                out.append(self.episodes[row].step(one, prev)[0].detach())
        return torch.cat(out)  # (b, 6)


class Seen(SelfAdaptingPolicy):
    """Records every row's inner steps after each predict (in ``seen``, shared by copies)."""

    def predict(self, *args, **kwargs):
        actions, state = super().predict(*args, **kwargs)
        self.seen.extend(weights.inner_steps for weights in state.memory[0])
        return actions, state


EVERY_STEP = ("channels=8", "every=1", "inner_steps=1", "inner_lr=0.5")  # adapts before an episode's 2nd step


def savn_for(dataset, *options: str, **kw):
    """A small SAVN model for ``dataset`` (default options: :data:`EVERY_STEP`)."""
    return small_model(dataset, seed=1, variant="savn", options=options or EVERY_STEP, precision="fp32",
                       **{"seq_len": 1, **kw}).eval()


@pytest.mark.parametrize(("acting", "done_mask", "extra", "limit"), [
    ("sample", False, {}, 3),
    ("greedy", True, {"action_feedback": True, "seq_len": 2}, 1),  # the Done mask: long episodes
])
def test_the_policy_plays_as_the_state_id_agent(synthetic, acting, done_mask, extra, limit):
    model = savn_for(synthetic, **extra)
    shared = shared_copy(model)
    kw = dict(runs=2, seed=3, acting=acting, done_mask=done_mask, resamples=0, episodes_limit=limit)
    policy = Seen(model)
    policy.seen = []
    got, want = played_alike(synthetic, StateIdSAVN(model, synthetic, "savn"), policy, **kw)
    assert got["overall"] == want["overall"]
    assert max(policy.seen) == 1  # rows adapted
    assert all(torch.equal(p, shared[n]) for n, p in model.named_parameters())


@pytest.mark.slow  # acting x Done mask x window, 8 episodes spread over the val rooms
@pytest.mark.parametrize(("acting", "done_mask"), [("sample", False), ("greedy", False), ("sample", True),
                                                   ("greedy", True)])
def test_the_policy_plays_as_the_state_id_agent_everywhere(synthetic, acting, done_mask):
    for extra in ({}, {"action_feedback": True, "seq_len": 2}):
        model = savn_for(synthetic, "channels=8", "every=2", "inner_steps=3", "inner_lr=0.5", **extra)
        kw = dict(runs=2, seed=5, acting=acting, done_mask=done_mask, resamples=0, episodes_limit=8)
        played_alike(synthetic, StateIdSAVN(model, synthetic, "savn"), SelfAdaptingPolicy(model), **kw)


def test_episode_start_gives_a_row_the_shared_weights_again(synthetic):
    model = savn_for(synthetic, "channels=8", "every=1", "inner_steps=2", "inner_lr=0.5")
    params = dict(model.named_parameters())
    policy = SelfAdaptingPolicy(model)
    targets = np.array([3, 7])
    frames = [state_observations(synthetic, np.array([s, s + 5]), targets) for s in (10, 11, 12)]
    _, state = policy.predict(frames[0], None)
    _, state = policy.predict(frames[1], state)  # an inner step before the second
    assert [w.inner_steps for w in state.memory[0]] == [1, 1]
    assert all(not torch.equal(w.weights["policy_net.actor.weight"], params["policy_net.actor.weight"])
               for w in state.memory[0])
    # the same state twice (each takes its inner step on the same rows): it is left as it was
    _, going_on = policy.predict(frames[2], state, np.array([False, False]))
    _, restarted = policy.predict(frames[2], state, np.array([False, True]))
    assert [w.inner_steps for w in state.memory[0]] == [1, 1] and [len(w.rows) for w in state.memory[0]] == [1, 1]
    assert [w.inner_steps for w in going_on.memory[0]] == [2, 2]
    _, fresh = policy.predict({k: v[1:] for k, v in frames[2].items()}, None)
    on, anew = restarted.memory[0]
    assert anew.inner_steps == 0 and all(w is params[n] for n, w in anew.weights.items())  # the shared weights
    assert all(torch.equal(a, b) for a, b in zip(anew.state, fresh.memory[0][0].state))  # as a first frame
    assert all(torch.equal(a, b) for a, b in zip(on.state, going_on.memory[0][0].state))  # row 0 goes on
    assert not torch.equal(anew.state[0], going_on.memory[0][1].state[0])
    assert restarted.select(np.array([1])).memory[0] == (anew,)


def test_a_savn_checkpoint_plays_in_a_gymnasium_loop(synthetic, tmp_path):
    """From the checkpoint: Policy.from_checkpoint, load_agent and finetune's validation all
    play it by the policy; one env, episode after episode, one state carried with
    ``episode_start`` at each reset, takes the state-id agent's greedy actions."""
    model = savn_for(synthetic)
    ckpt = write_checkpoint(tmp_path / "savn.pt", synthetic, "finetune", model=model)
    policy = Policy.from_checkpoint(ckpt)
    assert type(policy) is SelfAdaptingPolicy and policy.name == "a3c:savn.pt"
    assert type(A3CPolicy.from_checkpoint(ckpt)) is SelfAdaptingPolicy
    agent = load_agent(str(ckpt), synthetic)
    assert isinstance(agent, PolicyAgent) and type(agent.policy) is SelfAdaptingPolicy
    validation = policy_agent(model, synthetic)
    assert isinstance(validation, PolicyAgent) and type(validation.policy) is SelfAdaptingPolicy
    assert type(policy_agent(small_model(synthetic, variant="we"), synthetic)) is A3CAgent
    with pytest.raises(CrgnavError, match="A3CPolicy cannot play a model that adapts .* SelfAdaptingPolicy does"):
        A3CPolicy(model)
    with pytest.raises(CrgnavError, match="SelfAdaptingPolicy cannot play a model that does not adapt"):
        SelfAdaptingPolicy(small_model(synthetic, variant="we"))

    episodes = split_episodes(synthetic, "val")[:2]
    trace = _Trace(StateIdSAVN(policy.model, synthetic, "savn", acting="greedy"))
    play_episodes(synthetic, "val", trace, 0, episodes)
    env = OfflineNavEnv(synthetic, "val")
    state = None
    for i in range(len(episodes)):
        obs, _ = env.reset(options={"episode_index": i})
        start, actions, ended = True, [], False
        while not ended:
            action, state = policy.predict(obs, state, np.array([start]), deterministic=True)
            start = False
            actions.append(int(action))
            obs, _, terminated, truncated, _ = env.step(action)
            ended = terminated or truncated
        assert actions == trace.actions[i], i
        assert len(actions) < 3 or state.memory[0][0].inner_steps > 0


def test_the_docs_give_the_recipe_the_campaign_runs():
    from paper_tables import SAVN_RECIPE

    assert " ".join(SAVN_RECIPE) in (Path(__file__).resolve().parents[1] / "docs/models.md").read_text()


@pytest.mark.slow  # A3C's meta-update in a worker process, then evaluations
def test_savn_recipe_finetunes_from_scratch_and_evaluates(synthetic_dataset, synthetic, tmp_path):
    from paper_tables import FINETUNE, SAVN_RECIPE

    from toolkit.cli import main

    assert FINETUNE["savn"] == (None, SAVN_RECIPE)
    fine = tmp_path / "savn"
    assert main(["finetune", "--dataset", str(synthetic_dataset), "--out", str(fine), *SAVN_RECIPE,
                 "--model-option", "channels=8", "--hidden", "32", "--workers", "1", "--envs-per-worker", "2",
                 "--steps", "60", "--eval-every", "1000", "--eval-episodes", "4", "--no-progress"]) == 0
    ckpt = torch.load(fine / "best.pt", weights_only=True)
    cfg = ckpt["model_config"]
    assert (cfg["variant"], cfg["bc_prior"], cfg["lstm_layers"]) == ("savn", False, 1)
    assert "every=6" in cfg["options"] and "inner_steps=4" in cfg["options"]
    assert any(k.startswith("extractor.interaction_loss.") for k in ckpt["model_state"])
    agent = load_agent(str(fine / "best.pt"), synthetic)
    assert isinstance(agent.policy, SelfAdaptingPolicy)
    result = evaluate_agent(synthetic, "val", agent, runs=1, episodes_limit=4)
    assert result["overall"]["episodes"] == 4
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--split", "test", "--agent",
                 str(fine / "best.pt"), "--episodes-limit", "3", "--json", str(tmp_path / "eval.json")]) == 0
