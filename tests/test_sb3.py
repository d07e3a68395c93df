"""VectorObservation (no SB3 needed) and Stable-Baselines3 on the env (skipped without the extra)."""

from __future__ import annotations

import importlib.util
import json
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest

from toolkit import constants as K
from toolkit.env import ENV_ID
from toolkit.wrappers import VectorObservation, vector_observations

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flat", [False, True])
def test_vector_observation_spaces_and_values(synthetic, flat):
    env = VectorObservation(gymnasium.make(ENV_ID, dataset=synthetic, split="train"), flat=flat)
    obs, _ = env.reset(seed=0)
    c = synthetic.feature_shape[0]
    for step in range(30):
        assert env.observation_space.contains(obs)
        state, target = env.unwrapped.state, env.unwrapped._target
        want = vector_observations(synthetic, [state], [target], flat=flat)
        if flat:
            np.testing.assert_array_equal(obs, want[0])
            assert obs.ndim == 1
        else:
            assert all(v.ndim == 1 for k, v in obs.items() if k != "target")
            np.testing.assert_allclose(obs["features"], synthetic.features[state].astype(np.float32).mean(axis=(1, 2)))
            assert obs["features"].shape == (c,) and obs["target"] == target
            np.testing.assert_array_equal(obs["nodes"], synthetic.nodes[state].ravel())
        obs, _, term, trunc, _ = env.step(step % K.DONE)
        if term or trunc:
            obs, _ = env.reset()


def test_sb3_check_env_and_make_vec_env(synthetic):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env
    from stable_baselines3.common.env_util import make_vec_env

    for flat in (False, True):
        env = VectorObservation(gymnasium.make(ENV_ID, dataset=synthetic, split="train"), flat=flat)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the wrapped env draws no SB3 warning at all
            check_env(env)
    envs = make_vec_env(ENV_ID, n_envs=2, seed=0, wrapper_class=VectorObservation,
                        env_kwargs={"dataset": synthetic, "split": "train", "render_mode": "rgb_array"})
    obs = envs.reset()
    assert obs["features"].shape == (2, synthetic.feature_shape[0])
    obs, rewards, dones, infos = envs.step(np.array([K.MOVE_AHEAD, K.DONE]))
    assert dones[1] and rewards.shape == (2,)
    frame = envs.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3


@pytest.mark.slow
def test_sb3_ppo_example_trains_and_scores(synthetic_dataset, tmp_path):
    pytest.importorskip("stable_baselines3")
    spec = importlib.util.spec_from_file_location("sb3_ppo", ROOT / "examples" / "sb3_ppo.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    payload = example.main(["--dataset", str(synthetic_dataset), "--steps", "256", "--envs", "2",
                            "--runs", "2", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "evaluate.json").read_text())
    assert saved["overall"] == json.loads(json.dumps(payload["overall"]))
    assert saved["runs"] == 2 and saved["split"] == "val"
    assert 0.0 <= saved["overall"]["sr"] <= 1.0 and saved["overall"]["spl"] <= saved["overall"]["sr"]
    assert (tmp_path / "ppo.zip").is_file() and (tmp_path / "progress.csv").is_file()
