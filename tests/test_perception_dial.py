"""experiments/perception_dial.py: one model scored across perceptions, resumable cells, the
figure and the table; datasets of other recipes or episodes refused in one line."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from toolkit.errors import CrgnavError
from toolkit.offline.dataset import open_dataset
from toolkit.testing import tiny_recipe, write_checkpoint, write_perception_copy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import perception_dial  # noqa: E402


@pytest.fixture
def dial(synthetic_dataset, tmp_path):
    """The synthetic rooms as oracle and noisy builds, and a checkpoint trained on each."""
    oracle = write_perception_copy(synthetic_dataset, tmp_path / "oracle.h5", "oracle")
    noisy = write_perception_copy(synthetic_dataset, tmp_path / "noisy.h5", "noisy", miss_prob=0.2)
    a = write_checkpoint(tmp_path / "oracle.pt", open_dataset(oracle, load_observations=False))
    b = write_checkpoint(tmp_path / "noisy.pt", open_dataset(noisy, load_observations=False), seed=1)
    return oracle, noisy, a, b


def test_labels_and_quality_of_the_datasets(dial):
    oracle, noisy, _, _ = dial
    points = perception_dial.load_points([str(oracle), f"my label={noisy}"], "test")
    assert [p.label for p in points] == ["oracle", "my label"]
    assert perception_dial.perception_label({"mode": "noisy", "noise": {"miss_prob": 0.2, "box_jitter": 0.0}}) \
        == "noisy (miss 0.2)"
    q = points[0].quality
    assert 0 < q["recall"] <= 1 and 0 < q["precision"] <= 1
    assert points[0].quality == points[1].quality  # the same node rows under another perception record


def test_other_recipes_episodes_and_bad_agents_are_refused(dial, synthetic_dataset, tmp_path):
    from toolkit.testing import write_synthetic_dataset

    oracle, noisy, a, b = dial
    other = write_perception_copy(write_synthetic_dataset(tmp_path / "s1.h5", seed=1), tmp_path / "o1.h5", "noisy",
                                  miss_prob=0.1)
    with pytest.raises(CrgnavError, match="differ in seed"):
        perception_dial.load_points([str(oracle), str(other)], "test")
    with pytest.raises(CrgnavError, match="same label"):
        perception_dial.load_points([str(oracle), str(oracle)], "test")
    with pytest.raises(CrgnavError, match="names 1 checkpoints for 2 datasets"):
        perception_dial.load_agents([], [f"each={a}"], 2)
    with pytest.raises(CrgnavError, match="no agents"):
        perception_dial.load_agents([], [], 2)
    wide = write_checkpoint(tmp_path / "wide.pt", open_dataset(write_synthetic_dataset(
        tmp_path / "wide.h5", appearance_dim=6), load_observations=False))
    points = perception_dial.load_points([str(oracle), str(noisy)], "test")
    with pytest.raises(CrgnavError, match="appearance_dim"):  # the shapes are never waived
        perception_dial.check_agents(perception_dial.load_agents([f"w={wide}"], [], 2), points, "test")


@pytest.mark.slow  # scores four cells through toolkit evaluate
def test_dial_scores_every_cell_once_and_draws_the_figure(dial, tmp_path, capsys):
    oracle, noisy, a, b = dial
    out = tmp_path / "dial"
    argv = ["--datasets", str(oracle), str(noisy), "--agent", f"CRG-TSR={a}", "--matched", f"Each level={a},{b}",
            "--out", str(out), "--runs", "1", "--resamples", "50", "--episodes-limit", "4"]
    assert perception_dial.main(argv) == 0
    cells = sorted(p.relative_to(out).as_posix() for p in (out / "cells").rglob("*.json"))
    assert cells == ["cells/noisy-miss-0.2/crg-tsr.json", "cells/noisy-miss-0.2/each-level.json",
                     "cells/oracle/crg-tsr.json", "cells/oracle/each-level.json"]
    shifted = json.loads((out / "cells/noisy-miss-0.2/crg-tsr.json").read_text())["perception"]
    assert shifted["differs"] and shifted["checkpoint"]["mode"] == "oracle"
    own = json.loads((out / "cells/noisy-miss-0.2/each-level.json").read_text())["perception"]
    assert not own["differs"]  # the matched line's checkpoint was trained on this perception
    report = json.loads((out / "perception_dial.json").read_text())
    assert len(report["cells"]) == 4 and [d["label"] for d in report["datasets"]] == ["oracle", "noisy (miss 0.2)"]
    # each line's change against the first dataset, paired on the episodes: the cells' SR difference
    sr = {(c["agent"], c["dataset_index"]): c["sr"] for c in report["cells"]}
    changes = {c["agent"]: c for c in report["changes"]}
    assert set(changes) == {"CRG-TSR", "Each level"}
    for agent, c in changes.items():
        assert c["sr_change"] == pytest.approx(sr[agent, 1] - sr[agent, 0])
        assert c["low"] <= c["sr_change"] <= c["high"] and 0 < c["p_value"] <= 1
    table = (out / "perception_dial.md").read_text()
    assert "| CRG-TSR |" in table and "| Each level |" in table and "node rows" in table
    assert "SR change against oracle" in table
    row = {agent: next(line for line in table.splitlines() if line.startswith(f"| {agent} |"))
           for agent in ("CRG-TSR", "Each level")}  # the first table's rows: SR per dataset
    assert row["CRG-TSR"].count(" *") == 1 and row["Each level"].count(" *") == 2  # * marks its own perception
    assert (out / "perception_dial.png").stat().st_size > 0
    stamp = {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("*.json")}
    capsys.readouterr()
    assert perception_dial.main(argv) == 0  # finished: no cell is scored again
    assert "== toolkit evaluate" not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("*.json")} == stamp
    moved = [f"CRG-TSR={b}" if x == f"CRG-TSR={a}" else x for x in argv]  # another checkpoint, a scored label
    assert perception_dial.main(moved) == 2
    assert "scored for another checkpoint" in capsys.readouterr().err
    # a checkpoint from before perception was recorded: no cell is marked as its own
    old = torch.load(a, weights_only=False)
    old.pop("observation_contract")
    torch.save(old, tmp_path / "unrecorded.pt")
    assert perception_dial.main([*argv, "--agent", f"Unrecorded={tmp_path / 'unrecorded.pt'}"]) == 0
    table = (out / "perception_dial.md").read_text()
    assert next(line for line in table.splitlines() if line.startswith("| Unrecorded |")).count(" *") == 0


@pytest.mark.slow  # builds two PyBullet datasets of two bathrooms
def test_dial_on_tiny_builds_of_two_perceptions(tmp_path):
    from toolkit.offline.build import build_dataset

    paths = []
    rooms = {"val_scenes": 0, "test_scenes": 1, "room_types": ("bathroom",), "image_size": 32}
    for name, cfg in (("oracle", tiny_recipe(**rooms)),
                      ("noisy", tiny_recipe(**rooms, perception="noisy", miss_prob=0.3, depth_noise=0.2))):
        paths.append(tmp_path / f"{name}.h5")
        build_dataset(cfg, paths[-1], workers=1, progress=False)
    points = perception_dial.load_points([str(p) for p in paths], "test")
    assert points[0].quality["recall"] == pytest.approx(1.0) and points[0].quality["precision"] == pytest.approx(1.0)
    assert points[1].quality["recall"] < 1.0  # misses lower the noisy rows' recall
    ckpt = write_checkpoint(tmp_path / "a.pt", open_dataset(paths[0], load_observations=False))
    out = tmp_path / "dial"
    assert perception_dial.main(["--datasets", *map(str, paths), "--agent", f"BC={ckpt}", "--out", str(out),
                                 "--runs", "1", "--resamples", "50", "--episodes-limit", "3"]) == 0
    assert len(json.loads((out / "perception_dial.json").read_text())["cells"]) == 2
