"""Data contracts between stages: an agent scores on any dataset with its observation contract
(other rooms, other counts), is refused naming the field otherwise, resuming still demands the
same dataset; ``gather`` refuses non-finite observations."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from toolkit.agents import load_agent
from toolkit.cli import main
from toolkit.errors import CrgnavError
from toolkit.evaluate import evaluate_agent
from toolkit.models import ModelConfig, build_model
from toolkit.models.checkpoint import (
    check_compatible,
    load_checkpoint,
    observation_contract,
    save_checkpoint,
)
from toolkit.models.inputs import gather
from toolkit.offline.dataset import open_dataset
from toolkit.testing import SCENES, SMALL_MODEL, write_synthetic_dataset


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def ckpt_path(synthetic, tmp_path_factory):
    """A pretraining checkpoint of a small model, saved against the synthetic dataset."""
    path = tmp_path_factory.mktemp("compat") / "pre.pt"
    save_checkpoint(path, "pretrain", build_model(ModelConfig.for_dataset(synthetic, **SMALL_MODEL), seed=0), synthetic)
    return path


@pytest.fixture(scope="module")
def fresh_path(tmp_path_factory):
    """The same recipe (contract) with other rooms: another seed, fewer and reordered scenes."""
    scenes = (SCENES[1], SCENES[0], SCENES[3], SCENES[5])  # 2 train, 1 val, 1 test
    return write_synthetic_dataset(tmp_path_factory.mktemp("fresh") / "fresh.h5", seed=7, scenes=scenes)


@pytest.fixture(scope="module")
def fresh(fresh_path):
    return open_dataset(fresh_path)


def _variant(ds, **attrs):
    """A shallow copy of ``ds`` whose file attributes differ by ``attrs`` (JSON-encoded)."""
    out = copy.copy(ds)
    out.attrs = {**ds.attrs, **{k: v if isinstance(v, int | str) else json.dumps(v) for k, v in attrs.items()}}
    return out


# ---------------------------------------------------------------------- portable agents
def test_checkpoint_scores_on_fresh_rooms(synthetic, fresh, fresh_path, ckpt_path, capsys):
    assert fresh.fingerprint != synthetic.fingerprint
    assert len(fresh.scenes) != len(synthetic.scenes)
    ckpt = load_checkpoint(ckpt_path)
    assert ckpt["observation_contract"] == observation_contract(fresh)
    check_compatible(ckpt, fresh)
    result = evaluate_agent(fresh, "test", load_agent(str(ckpt_path), fresh), runs=1)
    assert result["overall"]["episodes"] == len(fresh.episodes["test"])
    assert main(["evaluate", "--dataset", str(fresh_path), "--split", "val", "--agent", str(ckpt_path),
                 "--episodes-limit", "4"]) == 0
    assert "SR" in capsys.readouterr().out


def test_init_and_visualize_accept_fresh_rooms(fresh, ckpt_path):
    from rl.train import model_from_pretrain
    from toolkit.visualize import load_model

    model = model_from_pretrain(str(ckpt_path), fresh, {}, seed=0)
    assert model.config.seq_len == SMALL_MODEL["seq_len"]
    _, model = load_model(str(ckpt_path), fresh)
    assert not model.training


MISMATCHES = [
    ("feature_shape", {"feature_shape": [8, 3, 3]}, "[8, 2, 2]", "[8, 3, 3]"),
    ("appearance_dim", {"appearance_dim": 5}, "4", "5"),
    ("backbone", {"backbone": {"arch": "resnet18", "weights": "imagenet"}}, '"weights": "random"', "imagenet"),
    ("image_size", {"image_size": 32}, "16", "32"),
]


@pytest.mark.parametrize("field, attrs, have, want", MISMATCHES, ids=[m[0] for m in MISMATCHES])
def test_contract_mismatch_names_the_field(synthetic, ckpt_path, field, attrs, have, want):
    from rl.train import model_from_pretrain
    from toolkit.visualize import load_model

    other = _variant(synthetic, **attrs)
    loaders = (lambda: load_agent(str(ckpt_path), other), lambda: model_from_pretrain(str(ckpt_path), other, {}, 0),
               lambda: load_model(str(ckpt_path), other))
    for load in loaders:
        with pytest.raises(CrgnavError) as info:
            load()
        message = str(info.value)
        assert "\n" not in message and f"{field}: checkpoint " in message, message
        assert have in message and want in message and str(ckpt_path) in message, message
        others = {f for f, *_ in MISMATCHES} - {field}
        assert not any(f"{f}: " in message for f in others), message


def test_contract_mismatch_is_one_cli_line(synthetic_dataset, ckpt_path, tmp_path, capsys):
    copy_path = tmp_path / "imagenet.h5"
    shutil.copy(synthetic_dataset, copy_path)
    with h5py.File(copy_path, "r+") as fh:
        fh.attrs["backbone"] = json.dumps({"arch": "resnet18", "weights": "imagenet"})
    assert main(["evaluate", "--dataset", str(copy_path), "--agent", str(ckpt_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("toolkit evaluate: error: ") and "backbone: checkpoint" in err[0], err


def test_random_backbone_seed_is_in_the_contract(synthetic, ckpt_path):
    ckpt = load_checkpoint(ckpt_path)
    ckpt["observation_contract"]["backbone"] = {"arch": "resnet18", "weights": "random", "seed": 0}
    check_compatible(ckpt, _variant(synthetic, backbone={"arch": "resnet18", "weights": "random", "seed": 0}))
    with pytest.raises(CrgnavError, match=r"backbone: .*\"seed\": 0.*\"seed\": 3.* seed is the dataset's build"):
        check_compatible(ckpt, _variant(synthetic, backbone={"arch": "resnet18", "weights": "random", "seed": 3}))
    # a state-dict backbone is its sha256, wherever the file was
    ckpt["observation_contract"]["backbone"] = observation_contract(
        _variant(synthetic, backbone={"arch": "resnet18", "weights": "file", "path": "/a/w.pt", "sha256": "ab"}))["backbone"]
    check_compatible(ckpt, _variant(synthetic, backbone={"arch": "resnet18", "weights": "file", "path": "/b/w.pt",
                                                         "sha256": "ab"}))


def test_category_list_is_in_the_contract(synthetic, ckpt_path):
    ckpt = load_checkpoint(ckpt_path)
    cats = list(ckpt["observation_contract"]["categories"])
    cats[3] = "Spaceship"
    ckpt["observation_contract"]["categories"] = cats
    with pytest.raises(CrgnavError, match="categories differ at index 3 \\(checkpoint 'Spaceship'"):
        check_compatible(ckpt, synthetic)


def test_older_checkpoints_are_checked_on_their_model_config(synthetic, fresh, ckpt_path, capsys):
    ckpt = load_checkpoint(ckpt_path)
    del ckpt["observation_contract"]
    check_compatible(ckpt, synthetic)  # the same build config: nothing to say
    assert capsys.readouterr().err == ""
    check_compatible(ckpt, fresh)  # fits the model config; the rest cannot be known
    assert "cannot be checked" in capsys.readouterr().err
    check_compatible(ckpt, _variant(synthetic, image_size=32))  # not recorded: not checked
    with pytest.raises(CrgnavError, match=r"appearance_dim: checkpoint 4, dataset 5 \(an older checkpoint"):
        check_compatible(ckpt, _variant(synthetic, appearance_dim=5))


def test_resuming_still_demands_the_same_dataset(synthetic, fresh_path, tmp_path):
    from rl.config import FinetuneConfig
    from rl.train import Trainer
    from toolkit.runs import RunFolder

    out = tmp_path / "run"
    out.mkdir()
    save_checkpoint(out / "last.pt", "finetune", build_model(ModelConfig.for_dataset(synthetic, **SMALL_MODEL)), synthetic)
    cfg = FinetuneConfig(dataset=str(fresh_path), out=str(out), resume=True, workers=1)
    with pytest.raises(CrgnavError, match="cannot resume .*built with config synthetic-0"):
        Trainer(cfg, RunFolder(out, "finetune", "sr", resume=True))


def test_pretraining_and_fine_tuning_resume_through_one_check(synthetic, fresh):
    from toolkit.models.checkpoint import check_same_dataset

    check_same_dataset({"dataset_fingerprint": synthetic.fingerprint}, synthetic, "x.pt")
    with pytest.raises(CrgnavError, match="cannot resume x.pt: .*built with config synthetic-0"):
        check_same_dataset({"dataset_fingerprint": synthetic.fingerprint}, fresh, "x.pt")


# ---------------------------------------------------------------------- finite observations
def _corrupt(ds, name: str, state: int, value: float):
    out = copy.copy(ds)
    if name == "appearance":  # packed: corrupt the row of a category present at ``state``
        out.appearance_rows = ds.appearance_rows.copy()
        out.appearance_rows[ds.appearance_index[state][ds.present[state]][0], 1] = value
        return out
    array = getattr(ds, name).copy()
    array[state].flat[5] = value
    setattr(out, name, array)
    return out


@pytest.mark.parametrize("name, value", [("features", np.nan), ("appearance", np.inf), ("nodes", -np.inf),
                                         ("nodes", np.nan)])
def test_gather_refuses_non_finite(synthetic, name, value):
    state = 137
    bad = _corrupt(synthetic, name, state, value)
    windows = np.array([[-1, 3], [state, state + 1], [5, state]])
    with pytest.raises(CrgnavError) as info:
        gather(bad, windows, np.zeros(3))
    message = str(info.value)
    scene = synthetic.scenes[int(synthetic.scene_of_state[state])].scene_id
    assert "\n" not in message and synthetic.path in message and f" {name} " in message, message
    assert f"global state {state} (scene {scene}), 1 state(s)" in message and "rebuild" in message, message
    gather(bad, np.array([[-1, 3], [4, 5]]), np.zeros(2))  # the bad state not in the batch: fine


def test_gather_padding_and_large_values_are_not_flagged(synthetic):
    bad = _corrupt(synthetic, "features", 0, np.nan)  # state 0 is what padding rows read, then zero
    obs = gather(bad, np.array([[-1, -1, 4]]), np.zeros(1))
    assert bool(torch.isfinite(obs.features).all())
    big = copy.copy(synthetic)
    big.nodes = np.full_like(synthetic.nodes, 3e38)  # finite, but their sum overflows: the exact test decides
    assert gather(big, np.array([[1, 2]]), np.zeros(1)).nodes.max() == pytest.approx(3e38)


@pytest.mark.parametrize("kind", ["pretrain", "finetune"])
def test_checkpoint_round_trip_gives_identical_logits(synthetic, tmp_path, kind):
    """save_checkpoint -> load_agent: the agent's model returns the saved model's logits exactly."""
    from toolkit.models.inputs import gather

    model = build_model(ModelConfig.for_dataset(synthetic, **SMALL_MODEL), seed=3).eval()
    with torch.no_grad():  # move the weights off their initialization
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path / f"{kind}.pt"
    save_checkpoint(path, kind, model, synthetic)
    agent = load_agent(str(path), synthetic)
    loaded = agent.model.eval()
    windows = np.stack([np.arange(i, i + 2) for i in range(0, 12, 2)])  # (6, L=2) state ids
    obs = gather(synthetic, windows, np.arange(6) % 22)
    prev = torch.full((6, 1), 6)
    with torch.no_grad():
        want, got = model(obs, prev)[0], loaded(obs, prev)[0]
        assert torch.equal(want, got)
        assert torch.equal(model.action_head(model.represent(obs), obs.target),
                           loaded.action_head(loaded.represent(obs), obs.target))


def test_checkpoints_written_by_crgnav_0_1_still_play(synthetic):
    """Checkpoints written before the model registry and the run folder (tests/data, made by
    commit 71192b0 on the default synthetic dataset) load and score as they did then (within
    one episode: fp32 rounding may differ between CPUs)."""
    from toolkit.agents import load_agent
    from toolkit.evaluate import evaluate_agent

    folder = Path(__file__).parent / "data" / "v0.1-checkpoints"
    recorded = json.loads((folder / "scores.json").read_text())
    for name, want in recorded["scores"].items():
        agent = load_agent(str(folder / name), synthetic)
        got = evaluate_agent(synthetic, recorded["split"], agent, runs=recorded["runs"], seed=recorded["seed"])
        episodes = got["overall"]["episodes"]
        assert abs(got["overall"]["sr"] - want["sr"]) <= 1 / episodes + 1e-9, (name, got["overall"], want)
