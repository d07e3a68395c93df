"""The expert scores 1/1 (graph, distances, success test and metrics agree); CLI and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from toolkit.agents import ExpertAgent, RandomAgent, load_agent, register_checkpoint_loader
from toolkit.cli import main
from toolkit.errors import CrgnavError
from toolkit.evaluate import evaluate_agent, play_episodes, split_episodes
from toolkit.offline.dataset import open_dataset
from toolkit.offline.expert import optimal_actions


@pytest.mark.parametrize("split", ["val", "test"])
def test_expert_scores_one(eval_dataset, split):
    ds = open_dataset(eval_dataset, splits=(split,))
    agg = evaluate_agent(ds, split, "expert", runs=2, seed=0)
    for m in [agg["overall"], *agg["per_room_type"].values()]:
        assert m["sr"] == 1.0 and m["spl"] == 1.0 and m["sr_std"] == 0.0
        assert m["sr_l5"] in (1.0, None) and m["spl_l5"] in (1.0, None)
    assert agg["overall"]["episodes"] == len(ds.episodes[split])


def test_expert_follows_distances_everywhere(eval_dataset):
    ds = open_dataset(eval_dataset, load_observations=False)
    for i in range(len(ds.scenes)):
        s = ds.scenes[i]
        for t in ds.targets(i):
            d = ds.distance[s.offset : s.stop, t]
            states = s.offset + np.flatnonzero(d > 0)
            a = optimal_actions(ds, states, np.full(len(states), t))
            goal = ds.goal[states, t]
            assert (a[goal] == 5).all() and (a[~goal] < 5).all()
            nxt = ds.transitions[states[~goal], a[~goal]]
            assert (ds.distance[nxt, t] == d[states[~goal] - s.offset] - 1).all()


def test_expert_raises_when_unreachable(synthetic):
    d = synthetic.distance
    s, t = np.argwhere(d == -1)[0]
    with pytest.raises(CrgnavError, match="unreachable"):
        optimal_actions(synthetic, [s], [t])


def test_episode_lengths_match_the_env(synthetic):
    """Random agent in the lockstep evaluator == the same actions in OfflineNavEnv."""
    from toolkit.env import OfflineNavEnv

    episodes = split_episodes(synthetic, "val")
    recorder = _Recorder(RandomAgent())
    results = play_episodes(synthetic, "val", recorder, 3, episodes)
    env = OfflineNavEnv(synthetic, "val")
    for i, r in enumerate(results):
        _, info = env.reset(options={"episode_index": i})
        for a in recorder.actions[i]:
            _, _, term, trunc, info = env.step(a)
        assert term or trunc
        assert (info["success"], info["episode_length"], info["l_opt"]) == (r.success, r.length, r.l_opt)


class _Recorder:
    def __init__(self, agent):
        self.agent, self.actions = agent, {}

    def reset(self, targets, seed):
        self.actions = {i: [] for i in range(len(targets))}
        self.agent.reset(targets, seed)

    def act(self, rows, states, targets, prev, history):
        a = self.agent.act(rows, states, targets, prev, history)
        for r, x, s in zip(rows, a, states):
            assert history[r][-1] == s
            self.actions[int(r)].append(int(x))
        return a


def test_random_runs_are_seeded(synthetic):
    a = evaluate_agent(synthetic, "test", RandomAgent(), runs=3, seed=5)
    b = evaluate_agent(synthetic, "test", "random", runs=3, seed=5)
    assert a == b
    assert 0.0 <= a["overall"]["sr"] < 0.6 and a["runs"] == 3
    assert len(a["per_run"]) == 3


def test_cli_expert_json(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "res" / "val.json"
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--split", "val", "--agent", "expert",
                 "--runs", "2", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "overall" in printed and "100.0(0.0)" in printed and "1.000(0.000)" in printed
    result = json.loads(out.read_text())
    assert result["runs"] == 2 and result["agent"] == "expert" and result["split"] == "val"
    assert result["dataset"] == str(synthetic_dataset)
    for m in [result["overall"], *result["per_room_type"].values()]:
        for key in ("sr", "spl", "sr_l5", "spl_l5"):
            assert m[key] == 1.0 and m[f"{key}_std"] == 0.0
        assert m["episodes"] > 0
    assert set(result["per_room_type"]) == {"kitchen", "living_room"}


def test_cli_episodes_limit(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--split", "test", "--agent", "random",
                 "--episodes-limit", "5", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["overall"]["episodes"] == 5


@pytest.mark.parametrize(("args", "message"), [
    (["--dataset", "MISSING", "--split", "val", "--agent", "expert"], "dataset not found"),
    (["--split", "dev", "--agent", "expert"], "unknown split"),
    (["--split", "train", "--agent", "expert"], "no train episodes"),
    (["--split", "val", "--agent", "nonsense"], "unknown agent"),
    (["--split", "val", "--agent", "expert", "--runs", "0"], "--runs"),
])
def test_cli_errors_are_one_line(synthetic_dataset, tmp_path, capsys, args, message):
    if "--dataset" not in args:
        args = ["--dataset", str(synthetic_dataset), *args]
    args = [str(tmp_path / a) if a == "MISSING" else a for a in args]
    assert main(["evaluate", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("toolkit evaluate: error:")


def test_checkpoint_agents(synthetic, tmp_path):
    import torch

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CrgnavError, match="not a readable"):
        load_agent(str(bad), synthetic)
    ckpt = tmp_path / "c.pt"
    torch.save({"kind": "unit-test", "dataset_fingerprint": synthetic.fingerprint}, ckpt)
    with pytest.raises(CrgnavError, match="no agent loader"):
        load_agent(str(ckpt), synthetic)
    register_checkpoint_loader("unit-test", lambda c, ds, seed, path: ExpertAgent(ds))
    assert isinstance(load_agent(str(ckpt), synthetic), ExpertAgent)
    torch.save({"kind": "unit-test", "dataset_fingerprint": "other"}, ckpt)
    with pytest.raises(CrgnavError, match="built with config"):
        load_agent(str(ckpt), synthetic)
