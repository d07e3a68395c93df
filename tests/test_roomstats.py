"""``toolkit room-stats``: room sizes and path-length distributions, checked by hand."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest

from toolkit.cli import main
from toolkit.constants import CATEGORY_INDEX, NUM_CATEGORIES
from toolkit.errors import CrgnavError
from toolkit.offline import schema
from toolkit.offline.roomstats import distribution, reach_stats, room_stats


def _group(info: dict, room_type: str, split: str) -> dict:
    return next(g for g in info["groups"] if (g["room_type"], g["split"]) == (room_type, split))


def test_distribution_by_hand():
    d = distribution(np.array([2, 3, 3, 5, 7]))
    assert d["count"] == 5 and d["mean"] == pytest.approx(4.0) and d["median"] == 3
    assert d["p90"] == pytest.approx(6.2)  # linear between 5 (p75) and 7 (p100)
    assert d["share_near"] == pytest.approx(3 / 5)  # L_opt <= 3: two moves and Done
    assert d["share_long"] == pytest.approx(2 / 5)  # L_opt >= 5
    assert distribution(np.zeros(0))["mean"] is None


def test_reach_stats_by_hand():
    # An L of four cells: (0, 0) (1, 0) (2, 0) (2, 1); pair distances 1 2 3 1 2 1.
    free, extent, geodesic = reach_stats(np.array([[0, 0], [0.25, 0], [0.5, 0], [0.5, 0.25]]))
    assert free == pytest.approx(4 * 0.0625) and extent == pytest.approx(6 * 0.0625)
    assert geodesic == pytest.approx(10 / 6)
    assert reach_stats(np.array([[1.0, 1.0]]))[2] == 0.0
    # A cut-off cell counts in the area, not in the geodesic: only the 1-move pair connects.
    free, extent, geodesic = reach_stats(np.array([[0, 0], [0.25, 0], [1.0, 0]]))
    assert free == pytest.approx(3 * 0.0625) and extent == pytest.approx(5 * 0.0625)
    assert geodesic == pytest.approx(1.0)


@pytest.fixture
def hand_file(synthetic_dataset, tmp_path):
    """The synthetic file's attributes with one hand-made 4-state val kitchen."""
    path = tmp_path / "hand.h5"
    shutil.copy(synthetic_dataset, path)
    fridge = CATEGORY_INDEX["Fridge"]
    with h5py.File(path, "a") as fh:
        del fh[schema.SCENES_GROUP]
        g = fh.create_group(schema.SCENES_GROUP).create_group("kitchen_val_00")
        # Three grid positions; state 1 looks down from the first.
        g["states"] = np.array([[0, 0, 0, 0], [0, 0, 0, 30], [0.25, 0, 90, 0], [0.5, 0, 90, 0]],
                               np.float32)
        goal = np.zeros((4, NUM_CATEGORIES), bool)
        goal[3, fridge] = True  # the Sink never succeeds: not a present target
        g["goal"] = goal
        distance = np.full((4, NUM_CATEGORIES), -1, np.int16)
        distance[:, fridge] = [3, 4, 2, 1]
        g["distance"] = distance
        g[schema.EPISODES] = np.array([[0, fridge, 3], [2, fridge, 2], [0, fridge, 3]], np.int32)
        spec = {"width": 2.0, "length": 1.5,
                "objects": [{"category": "Fridge"}, {"category": "Fridge"}, {"category": "Sink"}]}
        g.attrs.update({"room_type": "kitchen", "split": "val", "seed": 0, "spec": json.dumps(spec),
                        schema.COMPLETE_ATTR: True})
    return path


def test_hand_made_scene(hand_file):
    g = _group(room_stats(hand_file), "kitchen", "val")
    assert g["scenes"] == 1 and g["states"]["mean"] == 4
    assert g["floor_area"]["mean"] == pytest.approx(3.0)  # 2.0 m x 1.5 m
    assert g["free_area"]["mean"] == pytest.approx(3 * 0.25 ** 2)  # three positions
    assert g["extent"]["mean"] == pytest.approx(3 * 0.25 ** 2)  # in a row: 3 x 1 cells
    assert g["geodesic"]["mean"] == pytest.approx(4 / 3)  # pairs 1, 2 and 1 moves apart
    assert (g["objects"]["mean"], g["categories"]["mean"], g["targets"]["mean"]) == (3, 2, 1)
    lo = g["l_opt"]
    assert lo["count"] == 3 and lo["mean"] == pytest.approx(8 / 3) and lo["median"] == 3
    assert lo["share_near"] == 1.0 and lo["share_long"] == 0.0
    # Starts: horizon 0 and not already a success: states 0 (3 actions) and 2 (2 actions).
    near = g["nearest"]
    assert near["count"] == 2 and near["mean"] == pytest.approx(2.5) and near["max"] == 3


def test_synthetic_dataset(synthetic_dataset, synthetic):
    info = room_stats(synthetic_dataset)
    rows = {r["scene_id"]: r for r in info["scenes"]}
    # kitchen_train_0: 3 + 2 + 3 free cells in its layout.
    assert rows["kitchen_train_0"]["free_area"] == pytest.approx(8 * 0.0625)
    assert rows["kitchen_train_0"]["states"] == 8 * 16
    assert rows["kitchen_train_0"]["floor_area"] is None  # a layout, not a SceneSpec
    assert rows["kitchen_train_0"]["targets"] == 2
    for split in ("val", "test"):
        ep = synthetic.episodes[split]
        g = _group(info, "all", split)
        assert g["l_opt"]["count"] == len(ep) == 24
        assert g["l_opt"]["mean"] == pytest.approx(ep[:, 3].mean())
        assert g["l_opt"]["share_long"] == pytest.approx((ep[:, 3] >= 5).mean())
    # Every train start is counted once per present target (none is already a success).
    train = _group(info, "all", "train")["nearest"]
    pairs = 0
    for i in synthetic.scene_indices("train"):
        sc = synthetic.scenes[i]
        states = synthetic.states[sc.offset:sc.stop]
        dist = synthetic.distance[sc.offset:sc.stop]
        for t in np.flatnonzero(synthetic.goal[sc.offset:sc.stop].any(axis=0)):
            pairs += int(((states[:, 3] == 0) & (dist[:, t] > 1)).sum())
    assert train["count"] == pairs > 0
    assert _group(info, "all", "all")["scenes"] == 6


def test_preset_specs_only(tmp_path):
    from toolkit.offline.presets import load_preset, scene_plan
    from toolkit.scenes import SceneConfig, free_positions, generate_scene

    recipe = tmp_path / "two_baths.json"
    recipe.write_text(json.dumps({"train_scenes": 2, "val_scenes": 0, "test_scenes": 0,
                                  "size_scale": 0.8, "room_types": ["bathroom"]}))
    info = room_stats(preset=str(recipe))
    specs = [generate_scene(rt, seed, SceneConfig(size_scale=0.8))
             for _, rt, _, seed in scene_plan(load_preset(str(recipe)))]
    g = _group(info, "bathroom", "train")
    assert g["scenes"] == 2
    assert g["floor_area"]["mean"] == pytest.approx(np.mean([s.width * s.length for s in specs]))
    assert g["objects"]["max"] == max(len(s.objects) for s in specs)
    assert g["states"]["mean"] == pytest.approx(np.mean([16 * len(free_positions(s)) for s in specs]))
    assert g["l_opt"]["count"] == 0 and g["nearest"]["count"] == 0


def test_cli_json_and_errors(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "stats.json"
    assert main(["room-stats", str(synthetic_dataset), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Fixed episodes" in text and "| living_room | val" in text
    saved = json.loads(out.read_text())
    assert saved["groups"] == json.loads(json.dumps(room_stats(synthetic_dataset)["groups"]))
    assert main(["room-stats", str(tmp_path / "missing.h5")]) == 2
    assert main(["room-stats"]) == 2  # neither a file nor --preset
    assert "error:" in capsys.readouterr().err
    with pytest.raises(CrgnavError):
        room_stats(synthetic_dataset, preset="smoke")


# ---------------------------------------------------------------- per-type room sizes


def test_room_scales_leave_other_presets_alone():
    from toolkit.offline.presets import config_from_json, load_preset

    standard, ithor = load_preset("standard"), load_preset("ithor")
    assert "room_scales" not in standard.to_dict()  # so its fingerprint is what it always was
    assert standard.scene_scale("bedroom") == standard.size_scale == 0.8
    assert ithor.to_dict()["room_scales"] == {"bathroom": 0.95, "bedroom": 0.8}
    assert (ithor.scene_scale("kitchen"), ithor.scene_scale("bedroom")) == (0.9, 0.8)
    assert ithor.scenes_per_split() == {**standard.scenes_per_split(), "test": 2} and ithor.image_size == 128
    assert ithor.fingerprint() != replace(ithor, room_scales=()).fingerprint()
    back = config_from_json(json.dumps(ithor.to_dict()))  # as merge and resume read a file's
    assert back == ithor and back.recipe_fingerprint() == ithor.recipe_fingerprint()
    back.validate()


def test_room_scales_validated(tmp_path):
    from toolkit.offline.presets import BuildConfig, load_preset

    with pytest.raises(CrgnavError, match="attic"):
        BuildConfig(room_scales=(("attic", 1.0),)).validate()
    with pytest.raises(CrgnavError, match="kitchen scale"):
        BuildConfig(room_scales=(("kitchen", 5.0),)).validate()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"room_scales": [1, 2]}))
    with pytest.raises(CrgnavError, match="room_scales"):
        load_preset(str(bad))


def test_builder_uses_the_room_types_scale(monkeypatch, tmp_path):
    import toolkit.scenes
    from toolkit.offline.build import SceneTask, build_scene
    from toolkit.offline.presets import load_preset

    seen = []

    def fake_generate(room_type, seed, config):
        seen.append((room_type, config.size_scale))
        raise RuntimeError("stop after the spec")

    monkeypatch.setattr(toolkit.scenes, "generate_scene", fake_generate)
    for room_type in ("bathroom", "kitchen"):
        with pytest.raises(RuntimeError, match="stop"):
            build_scene(SceneTask(f"{room_type}_test_00", room_type, "test", 1), load_preset("ithor"), tmp_path)
    assert seen == [("bathroom", 0.95), ("kitchen", 0.9)]
