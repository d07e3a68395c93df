"""OfflineNavVectorEnv: equal to SyncVectorEnv of single envs step by step; rgb_array renders."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from toolkit import constants as K
from toolkit.env import ENV_ID, OfflineNavEnv
from toolkit.topdown import COLORS
from toolkit.vector_env import OfflineNavVectorEnv


def _sync(ds, n, **kw):
    return SyncVectorEnv([lambda: OfflineNavEnv(ds, **kw) for _ in range(n)])


def test_make_vec_gives_the_lockstep_env(synthetic_dataset):
    envs = gymnasium.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point",
                              dataset=str(synthetic_dataset), split="train")
    assert isinstance(envs.unwrapped, OfflineNavVectorEnv)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, info = envs.reset(seed=0)
    assert envs.observation_space.contains(obs)
    assert obs["features"].shape[0] == 3 and info["_state"].all()
    envs.close()


@pytest.mark.parametrize("split,max_steps", [("train", None), ("train", 4), ("val", None)])
def test_equals_sync_vector_env_of_single_envs(synthetic, split, max_steps):
    """Same seeds -> the same observations, rewards, flags and infos at every step, across
    many autoresets (random actions play Done one step in six; max_steps=4 truncates)."""
    n = 4
    vec = OfflineNavVectorEnv(n, synthetic, split, max_steps=max_steps)
    sync = _sync(synthetic, n, split=split, max_steps=max_steps)
    assert sync.metadata["autoreset_mode"] == vec.metadata["autoreset_mode"]
    assert vec.observation_space == sync.observation_space and vec.action_space == sync.action_space
    assert data_equivalence(vec.reset(seed=7), sync.reset(seed=7), exact=True)
    # a seed list, then an unseeded reset continuing each environment's generator
    assert data_equivalence(vec.reset(seed=[3, 1, 4, 1]), sync.reset(seed=[3, 1, 4, 1]), exact=True)
    assert data_equivalence(vec.reset(), sync.reset(), exact=True)
    ends = 0
    rng = np.random.default_rng(0)
    for _ in range(400):
        actions = rng.integers(0, K.NUM_ACTIONS, n)
        ra, rb = vec.step(actions), sync.step(actions)
        assert data_equivalence(ra, rb, exact=True)
        assert vec.observation_space.contains(ra[0])
        ends += int(ra[2].sum() + ra[3].sum())
    assert ends > 10  # the comparison went through many autoresets


def test_next_step_autoreset_ignores_the_action(synthetic):
    vec = OfflineNavVectorEnv(2, synthetic, "train")
    vec.reset(seed=0)
    _, r, term, _, info = vec.step(np.array([K.DONE, K.ROTATE_LEFT]))
    assert term[0] and not term[1] and info["episode_length"].tolist() == [1, 1]
    _, r, term, trunc, info = vec.step(np.array([K.DONE, K.ROTATE_LEFT]))
    assert r[0] == 0.0 and not term[0] and not trunc[0] and info["episode_length"][0] == 0
    assert not term[1] and info["episode_length"][1] == 2


def test_fixed_episode_options_go_to_every_env(synthetic):
    vec = OfflineNavVectorEnv(3, synthetic, "val")
    _, info = vec.reset(options={"episode_index": 1})
    scene, start, target, l_opt = synthetic.episodes["val"][1]
    assert (info["start"] == start).all() and (info["target_index"] == target).all()
    assert (info["l_opt"] == l_opt).all()


def test_partial_reset_with_a_mask(synthetic):
    vec, sync = OfflineNavVectorEnv(3, synthetic, "train"), _sync(synthetic, 3, split="train")
    for envs in (vec, sync):
        envs.reset(seed=5)
        envs.step(np.array([K.MOVE_AHEAD, K.DONE, K.ROTATE_LEFT]))
    mask = np.array([False, True, False])
    a, b = vec.reset(options={"reset_mask": mask}), sync.reset(options={"reset_mask": mask.copy()})
    assert a[1]["episode_length"].tolist() == [1, 0, 1]
    np.testing.assert_array_equal(a[0]["features"], b[0]["features"])
    assert {k: v[1] for k, v in a[1].items()} == {k: v[1] for k, v in b[1].items()}
    actions = np.array([K.ROTATE_RIGHT, K.MOVE_AHEAD, K.DONE])
    assert data_equivalence(vec.step(actions)[:4], sync.step(actions)[:4], exact=True)
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.zeros(3, dtype=bool)})


def test_bad_actions(synthetic):
    vec = OfflineNavVectorEnv(2, synthetic, "train")
    with pytest.raises(RuntimeError):
        vec.step(np.zeros(2, dtype=int))
    vec.reset(seed=0)
    with pytest.raises(ValueError):
        vec.step(np.zeros(3, dtype=int))
    with pytest.raises(ValueError):
        vec.step(np.array([0, K.NUM_ACTIONS]))
    with pytest.raises(ValueError):
        OfflineNavVectorEnv(2, synthetic, "train", render_mode="human")


def _has(img, color):
    return bool((img == np.array(color, dtype=np.uint8)).all(axis=-1).any())


def test_rgb_array_frames(synthetic):
    env = gymnasium.make(ENV_ID, dataset=synthetic, split="train", render_mode="rgb_array").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=False)  # renders in every mode, through the registered spec
    env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert _has(first, COLORS["agent"]) and _has(first, COLORS["goal"])
    frames = [first]
    for _ in range(4):
        env.step(K.MOVE_AHEAD if len(frames) % 2 else K.ROTATE_RIGHT)
        frames.append(env.render())
    assert all(f.shape == first.shape for f in frames)
    assert any(not np.array_equal(first, f) for f in frames[1:])  # the agent's pose is drawn
    vec = OfflineNavVectorEnv(2, synthetic, "train", render_mode="rgb_array")
    vec.reset(seed=0)
    assert [f.shape[2] for f in vec.render()] == [3, 3]


def test_rgb_array_on_a_real_scene(smoke_dataset):
    env = OfflineNavEnv(smoke_dataset, "val", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert _has(img, COLORS["furniture"]) and _has(img, COLORS["target"])
