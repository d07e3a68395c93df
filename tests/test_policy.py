"""Observation-level policies (toolkit.policy) play exactly as the state-id agents; episode_start
begins rows anew; external agents (module:factory, SB3 zips) are scored by ``toolkit evaluate``."""

from __future__ import annotations

import json
import sys
import textwrap
import zipfile

import numpy as np
import pytest
import torch

from toolkit.agents import A3CAgent, BCAgent, PolicyAgent
from toolkit.cli import main
from toolkit.constants import DONE, ROTATE_LEFT
from toolkit.env import OfflineNavEnv, state_observations
from toolkit.errors import CrgnavError
from toolkit.evaluate import evaluate_agent, play_episodes, split_episodes
from toolkit.policy import A3CPolicy, BCPolicy, Policy
from toolkit.testing import small_model, write_checkpoint

AGENTS = {"bc": (BCAgent, BCPolicy, "pretrain"), "a3c": (A3CAgent, A3CPolicy, "finetune")}


def _model(ds, **overrides):
    return small_model(ds, seed=1, **overrides).eval()


class _Trace:
    """Records every episode's actions; passes acting / done_mask through to the agent."""

    def __init__(self, agent):
        self.agent, self.actions = agent, {}

    def reset(self, targets, seed):
        self.actions = {i: [] for i in range(len(targets))}
        self.agent.reset(targets, seed)

    def act(self, rows, states, targets, prev, history):
        a = np.asarray(self.agent.act(rows, states, targets, prev, history))
        for r, x in zip(rows.tolist(), a.tolist()):
            self.actions[r].append(x)
        return a


def played_alike(ds, reference, policy, **kw) -> tuple[dict, dict]:
    """``policy``'s and ``reference``'s val results on the same episodes and sampling seeds
    (``kw``: evaluate_agent's), asserting equal episode records."""
    got, want = evaluate_agent(ds, "val", policy, **kw), evaluate_agent(ds, "val", reference, **kw)
    assert got["episode_records"] == want["episode_records"]
    return got, want


# ---------------------------------------------------------------------- the same agent
@pytest.mark.parametrize(("kind", "acting", "done_mask", "extra"), [
    ("bc", "sample", False, {}),
    ("a3c", "greedy", True, {}),  # the Done mask: long episodes, so fewer of them
    ("a3c", "sample", False, {"action_feedback": True}),  # the stalled flag from repeated frames
    ("a3c", "sample", False, {"variant": "hoz"}),  # an episodic memory (the zone graph) in the state
    ("a3c", "greedy", False, {"variant": "org", "options": ("tpn=true",)}),  # a takeover hook (deadlocks)
    ("bc", "greedy", False, {"variant": "org", "options": ("tpn=true",)}),
])
def test_policy_plays_as_the_state_id_agent(synthetic, kind, acting, done_mask, extra):
    agent_class, policy_class, _ = AGENTS[kind]
    model = _model(synthetic, **extra)
    kw = dict(runs=2, seed=3, acting=acting, done_mask=done_mask, resamples=0, episodes_limit=3 if done_mask else 12)
    got, want = played_alike(synthetic, agent_class(model, synthetic), policy_class(model), **kw)
    assert got["overall"] == want["overall"] and got["acting"] == acting and got["done_mask"] is done_mask


@pytest.mark.slow  # every kind x acting mode x Done mask, on the whole split
@pytest.mark.parametrize("kind", ["bc", "a3c"])
@pytest.mark.parametrize(("acting", "done_mask"), [("sample", False), ("greedy", False), ("sample", True),
                                                   ("greedy", True)])
def test_policy_plays_as_the_state_id_agent_everywhere(synthetic, kind, acting, done_mask):
    agent_class, policy_class, _ = AGENTS[kind]
    for extra in ({}, {"action_feedback": True}):
        model = _model(synthetic, **extra)
        kw = dict(runs=2, seed=5, acting=acting, done_mask=done_mask, resamples=0)
        played_alike(synthetic, agent_class(model, synthetic), policy_class(model), **kw)


def test_cli_checkpoint_scores_as_the_state_id_agent(synthetic_dataset, synthetic, tmp_path, capsys):
    """``toolkit evaluate --agent CKPT`` (the policy path) gives the state-id agent's episodes."""
    from toolkit.models.checkpoint import load_checkpoint, model_from_checkpoint

    ckpt = write_checkpoint(tmp_path / "a3c.pt", synthetic, "finetune", model=_model(synthetic))
    out = tmp_path / "r.json"
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--agent", str(ckpt), "--runs", "2",
                 "--seed", "4", "--episodes-limit", "10", "--resamples", "0", "--json", str(out)]) == 0
    assert "a3c.pt" in capsys.readouterr().out
    model = model_from_checkpoint(load_checkpoint(ckpt)).eval()
    want = evaluate_agent(synthetic, "val", A3CAgent(model, synthetic), runs=2, seed=4, episodes_limit=10,
                          resamples=0)
    assert json.loads(out.read_text())["episode_records"] == json.loads(json.dumps(want["episode_records"]))


def test_single_env_loop_plays_as_the_evaluator(synthetic, tmp_path):
    """A Gymnasium loop over one env, episode after episode with one carried state and
    ``episode_start`` at each reset, takes the state-id agent's greedy actions."""
    ckpt = write_checkpoint(tmp_path / "a3c.pt", synthetic, "finetune", model=_model(synthetic))
    policy = Policy.from_checkpoint(ckpt)
    assert isinstance(policy, A3CPolicy) and policy.name == "a3c:a3c.pt" and policy.contract["appearance_dim"] == 4
    episodes = split_episodes(synthetic, "val")[:2]
    trace = _Trace(A3CAgent(policy.model, synthetic, acting="greedy"))
    play_episodes(synthetic, "val", trace, 0, episodes)
    env = OfflineNavEnv(synthetic, "val", copy_observations=False)  # read-only views: fine too
    state = None
    for i in range(len(episodes)):
        obs, _ = env.reset(options={"episode_index": i})
        start, actions, ended = True, [], False
        while not ended:
            action, state = policy.predict(obs, state, np.array([start]), deterministic=True)
            assert action.shape == () and action.dtype == np.int64
            start = False
            actions.append(int(action))
            obs, _, terminated, truncated, _ = env.step(action)
            ended = terminated or truncated
        assert actions == trace.actions[i], i


# ---------------------------------------------------------------------- the state
def test_episode_start_begins_those_rows_anew(synthetic):
    policy = A3CPolicy(_model(synthetic))
    rng = np.random.default_rng(0)
    targets = np.array([3, 7])

    def obs(n=2):
        return state_observations(synthetic, rng.integers(0, synthetic.num_states, n), targets[:n])

    _, state = policy.predict(obs(), None)
    _, state = policy.predict(obs(), state)  # two frames in
    assert state.window.valid.all() and (state.prev_action >= 0).all() and state.num_rows == 2
    before = [t.clone() for t in state.window if t is not None]
    now = obs()
    _, going_on = policy.predict(now, state, np.array([False, False]))
    _, restarted = policy.predict(now, state, np.array([False, True]))
    _, fresh = policy.predict({k: v[1:] for k, v in now.items()}, None)
    assert all(torch.equal(a, b) for a, b in zip(before, [t for t in state.window if t is not None]))  # unchanged
    for name, t in restarted.window._asdict().items():
        if t is None:
            continue
        assert torch.equal(t[1], fresh.window._asdict()[name][0]), name  # row 1: a first frame
        assert torch.equal(t[0], going_on.window._asdict()[name][0]), name  # row 0 goes on
    assert not restarted.window.valid[1, 0] and restarted.window.valid[0].all()
    for h_restart, h_fresh, h_on in zip(restarted.memory, fresh.memory, going_on.memory):
        # batches of 2 and of 1 row: the same LSTM step up to float rounding
        assert torch.allclose(h_restart[:, 1], h_fresh[:, 0], atol=1e-6) and torch.equal(h_restart[:, 0], h_on[:, 0])
        assert not torch.allclose(h_restart[:, 1], h_on[:, 1], atol=1e-3)
    assert restarted.select(np.array([1])).window.features.shape[0] == 1


def test_sampling_is_seeded_and_greedy_is_argmax(synthetic):
    policy = BCPolicy(_model(synthetic), seed=3)
    obs = state_observations(synthetic, np.arange(0, 400, 2), np.full(200, 5))
    a, _ = policy.predict(obs)
    policy.seed(3)
    assert (policy.predict(obs)[0] == a).all()
    assert (BCPolicy(policy.model, seed=4).predict(obs)[0] != a).any()
    greedy, state = policy.predict(obs, deterministic=True)
    with torch.inference_mode():
        logits = policy.model.imitation_heads(state.window)[0]
    assert (greedy == logits.argmax(-1).numpy()).all() and (greedy != a).any()


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda o: o.update(features=o["features"][:, :4]), "features is (4, 2, 2) per frame"),
    (lambda o: o.update(appearance=np.zeros((2, 22, 9), np.float16)), "appearance is (22, 9)"),
    (lambda o: o.pop("present"), "has no present"),
    (lambda o: o.update(target=np.array([0, 22])), "category indices"),
    (lambda o: o["nodes"].__setitem__((1, 0, 0), np.nan), "non-finite values (frame 1 of 2)"),
])
def test_policy_checks_observations_against_the_checkpoint(synthetic, tmp_path, edit, needle):
    policy = Policy.from_checkpoint(write_checkpoint(tmp_path / "bc.pt", synthetic, "pretrain"))
    obs = state_observations(synthetic, np.array([5, 9]), np.array([1, 2]))
    edit(obs)
    with pytest.raises(CrgnavError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        policy.predict(obs)


def test_policy_refuses_a_state_or_checkpoint_that_does_not_fit(synthetic, tmp_path):
    ckpt = write_checkpoint(tmp_path / "bc.pt", synthetic, "pretrain")
    policy = Policy.from_checkpoint(ckpt)
    _, state = policy.predict(state_observations(synthetic, np.array([5, 9]), np.array([1, 2])))
    with pytest.raises(CrgnavError, match="the state holds 2 rows, the observation 1 rows"):
        policy.predict(state_observations(synthetic, np.array([5]), np.array([1])), state)
    with pytest.raises(CrgnavError, match="episode_start has 3 values for 2"):
        policy.predict(state_observations(synthetic, np.array([5, 9]), np.array([1, 2])), state, np.ones(3))
    with pytest.raises(CrgnavError, match="played by BCPolicy, not by A3CPolicy"):
        A3CPolicy.from_checkpoint(ckpt)
    torch.save({"kind": "other"}, tmp_path / "other.pt")
    with pytest.raises(CrgnavError, match="no policy plays checkpoints of kind 'other'"):
        Policy.from_checkpoint(tmp_path / "other.pt")


# ---------------------------------------------------------------------- external agents
AGENT_MODULE = '''
import numpy as np

from toolkit.policy import Policy


def make():
    return Policy.from_checkpoint({ckpt!r})


class Turner:
    """Three turns left, then Done: its state, a step count per row, is its own (an array)."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        n = len(observation["target"])
        steps = np.zeros(n, np.int64) if state is None else np.where(episode_start, 0, state)
        return np.where(steps < 3, {left}, {done}), steps + 1


def turner():
    return Turner()


not_a_policy = object


def broken():
    raise RuntimeError("no weights here")
'''


@pytest.fixture
def agent_module(synthetic, tmp_path, monkeypatch):
    """A module ``crgnav_test_agents`` in the current folder (the cwd is imported from)."""
    ckpt = write_checkpoint(tmp_path / "bc.pt", synthetic, "pretrain", model=_model(synthetic))
    (tmp_path / "crgnav_test_agents.py").write_text(textwrap.dedent(AGENT_MODULE).format(
        ckpt=str(ckpt), left=ROTATE_LEFT, done=DONE))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "crgnav_test_agents", raising=False)
    yield ckpt
    sys.modules.pop("crgnav_test_agents", None)


def test_module_factory_agents_are_scored_by_toolkit_evaluate(synthetic_dataset, agent_module, tmp_path, capsys):
    base = ["evaluate", "--dataset", str(synthetic_dataset), "--episodes-limit", "8", "--resamples", "0",
            "--runs", "2"]
    for spec, name in ((str(agent_module), "ckpt.json"), ("crgnav_test_agents:make", "factory.json"),
                       ("crgnav_test_agents:turner", "turner.json")):
        assert main([*base, "--agent", spec, "--json", str(tmp_path / name)]) == 0
    capsys.readouterr()
    ckpt, factory, turner = (json.loads((tmp_path / n).read_text()) for n in ("ckpt.json", "factory.json",
                                                                             "turner.json"))
    assert factory["episode_records"] == ckpt["episode_records"] and factory["agent"] == "crgnav_test_agents:make"
    assert factory["acting"] == "sample" and factory["runs"] == 2
    for run in turner["episode_records"]["runs"]:  # the opaque state kept per episode, reset at each start
        assert run["length"] == [4] * 8


@pytest.mark.parametrize(("agent", "message"), [
    ("no_such_module_xyz:make", "no module named 'no_such_module_xyz'"),
    ("crgnav_test_agents:missing", "has no 'missing'"),
    ("crgnav_test_agents:not_a_policy", "no predict(observation, state, episode_start, deterministic)"),
    ("crgnav_test_agents:broken", "broken() failed: RuntimeError: no weights here"),
    ("model.zip", "loading one unpickles Python objects stored in the file, which can run code: add --trust-pickle"),
    ("model.zip --trust-pickle", "install the sb3 extra"),
])
def test_external_agent_errors_are_one_line(synthetic_dataset, agent_module, monkeypatch, capsys, agent, message):
    agent, *flags = agent.split()
    if agent.endswith(".zip"):  # an SB3 zip's JSON record, naming a PPO policy (nothing to unpickle)
        with zipfile.ZipFile(agent_module.parent / agent, "w") as archive:
            archive.writestr("data", json.dumps({"policy_class": {"__module__": "stable_baselines3.common.policies"}}))
        monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # as if the extra were not installed
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--agent", agent, *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("toolkit evaluate: error:"), err


def test_done_mask_needs_a_policy_with_logits(synthetic, agent_module):
    from toolkit.agents import load_agent

    agent = load_agent("crgnav_test_agents:turner", synthetic)
    assert isinstance(agent, PolicyAgent)
    with pytest.raises(CrgnavError, match="--done-mask needs a policy with logits"):
        evaluate_agent(synthetic, "val", agent, done_mask=True)
    assert evaluate_agent(synthetic, "val", load_agent("crgnav_test_agents:make", synthetic), done_mask=True,
                          episodes_limit=4, resamples=0)["done_mask"] is True


@pytest.mark.slow  # trains a PPO model for a few steps (seconds)
def test_sb3_zip_is_scored_by_toolkit_evaluate(synthetic_dataset, synthetic, tmp_path, capsys, monkeypatch):
    pytest.importorskip("stable_baselines3")
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))  # SB3's default: a new folder in /tmp per learn
    import gymnasium
    from stable_baselines3 import PPO

    from toolkit.env import ENV_ID
    from toolkit.wrappers import VectorObservation, vector_observations

    env = VectorObservation(gymnasium.make(ENV_ID, dataset=synthetic, split="train"))
    model = PPO("MultiInputPolicy", env, n_steps=16, batch_size=16, seed=0, device="cpu")
    model.learn(32)
    model.save(tmp_path / "ppo.zip")
    out = tmp_path / "r.json"
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--agent", str(tmp_path / "ppo.zip"), "--trust-pickle",
                 "--acting", "greedy", "--resamples", "0", "--json", str(out)]) == 0
    capsys.readouterr()

    class Vectors:  # the memoryless state-id way: the dataset's vectors of each state
        def reset(self, targets, seed):
            pass

        def act(self, rows, states, targets, prev, history):
            return model.predict(vector_observations(synthetic, states, targets), deterministic=True)[0]

    want = evaluate_agent(synthetic, "val", Vectors(), resamples=0)
    assert json.loads(out.read_text())["episode_records"] == json.loads(json.dumps(want["episode_records"]))
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--agent", str(tmp_path / "bad.zip")]) == 2
    assert "is not a Stable-Baselines3 model" in capsys.readouterr().err
