"""The code blocks of docs/dataset.md and docs/api.md run, against the synthetic dataset."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_DATASET = "datasets/build/smoke.h5"
DOC_CHECKPOINT = "runs/quickstart-smoke/pretrain/best.pt"


def python_blocks(doc: str) -> list[str]:
    """The ```python blocks of a markdown file, in order."""
    return re.findall(r"^```python\n(.*?)^```", (ROOT / doc).read_text(), flags=re.S | re.M)


def run_blocks(blocks: list[str], replacements: dict[str, str], doc: str) -> dict:
    namespace: dict = {"__name__": "__docs__"}
    for i, block in enumerate(blocks):
        for old, new in replacements.items():
            block = block.replace(old, new)
        try:
            exec(compile(block, f"{doc} block {i + 1}", "exec"), namespace)
        except Exception as exc:  # name the block in the failure
            raise AssertionError(f"{doc}, python block {i + 1} failed: {exc!r}\n{block}") from exc
    return namespace


def test_dataset_md_plain_h5py_example(synthetic_dataset, synthetic, capsys):
    (block,) = python_blocks("docs/dataset.md")
    assert len([line for line in block.splitlines() if line.strip()]) <= 11
    assert "crgnav" not in block and "toolkit" not in block  # plain h5py
    run_blocks([block], {DOC_DATASET: str(synthetic_dataset)}, "docs/dataset.md")
    out = capsys.readouterr().out.splitlines()
    scene_lines = [line for line in out if "MoveAhead from" in line]
    assert len(scene_lines) == len(synthetic.scenes)
    # the printed MoveAhead is the dataset's: scene-local ids read as the global table says
    for line in scene_lines:
        scene_id = line.split()[0]
        info = next(s for s in synthetic.scenes if s.scene_id == scene_id)
        g = info.offset + int(synthetic.transitions[info.offset, 0] - info.offset)
        x, z, rot, hor = synthetic.states[g]
        assert line.endswith(f"-> {x:.2f}|{z:.2f}|{int(rot)}|{int(hor)}"), line
    episodes = [line for line in out if "episode 0: find" in line]
    assert len(episodes) == sum(s.split != "train" for s in synthetic.scenes)


def test_api_md_snippets_run(synthetic_dataset, synthetic, tmp_path, capsys):
    from toolkit.models import ModelConfig, build_model
    from toolkit.models.checkpoint import save_checkpoint

    ckpt = tmp_path / "best.pt"
    cfg = ModelConfig.for_dataset(synthetic, seq_len=2, hidden=32, d_model=32, ffn_dim=32, bc_hidden=32,
                                  precision="fp32")
    save_checkpoint(ckpt, "pretrain", build_model(cfg, seed=0), synthetic)
    blocks = python_blocks("docs/api.md")
    assert len(blocks) >= 5
    ns = run_blocks(blocks, {DOC_DATASET: str(synthetic_dataset), DOC_CHECKPOINT: str(ckpt)}, "docs/api.md")
    assert ns["ds"].num_states == synthetic.num_states
    assert ns["image"].dtype == np.uint8 and ns["image"].shape[2] == 3
    assert abs(ns["thumbnail"].shape[0] - ns["image"].shape[0] / 2) <= 1
    assert ns["where"]["checkpoints"]["agent"]["path"] == str(ckpt)
    assert ns["rewards"].shape == (4,)  # the vector env's batch
    assert ns["vectors"]["features"].ndim == 1
    assert 0 <= ns["result"]["overall"]["sr"] <= 1 and ns["result"]["runs"] == 2
    assert ns["info"]["success"]  # the expert's episode
    assert "expert: success" in capsys.readouterr().out


@pytest.mark.parametrize("doc", ["docs/api.md", "docs/dataset.md"])
def test_docs_name_the_placeholder_paths(doc):
    text = "".join(python_blocks(doc))
    assert DOC_DATASET in text  # the test substitutes these; keep them in the snippets
