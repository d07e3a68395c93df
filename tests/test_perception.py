"""Perception: node rows by a rule a detector allows (never the success test), the perception
recipe field and file record, legacy files told apart, and the observation contract."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from toolkit.constants import NUM_CATEGORIES
from toolkit.errors import CrgnavError
from toolkit.offline.perception import (
    NoiseConfig,
    apply_noise,
    choose_rows,
    contract_perception,
    detect,
    perception_json,
    perception_of,
)
from toolkit.offline.presets import (
    LEGACY_PERCEPTION,
    BuildConfig,
    _digest,
    config_from_json,
    load_preset,
)
from toolkit.testing import tiny_learned_recipe

CUP = 3  # any category


def _frame(near_small: bool):
    """A 100 x 100 frame with two instances of one category: 0 large and 3 m away, 1 small
    (40 pixels, above the pixel threshold) at 1.0 m when ``near_small`` else 2.0 m. Only the
    success test of instance 1 changes between the two."""
    instance = np.full((100, 100), -1, np.int64)
    category = np.full((100, 100), -1, np.int64)
    depth = np.full((100, 100), 5.0, np.float32)
    distance = np.full((100, 100), 5.0, np.float32)
    instance[10:40, 10:40], category[10:40, 10:40] = 0, CUP  # 900 pixels
    depth[10:40, 10:40] = distance[10:40, 10:40] = 3.0
    instance[60:64, 60:70], category[60:64, 60:70] = 1, CUP  # 40 pixels
    near = 1.0 if near_small else 2.0
    depth[60:64, 60:70] = distance[60:64, 60:70] = near
    return instance, category, depth, distance


OBSERVED = ("boxes", "confidence", "depth", "present")


def test_flipping_goals_leaves_rows_unchanged():
    a, b = detect(*_frame(True)), detect(*_frame(False))
    assert a.goal[CUP] and not b.goal[CUP]  # the goal flag flips ...
    # ... the instance behind the row does not: the most visible one, far away in both frames
    np.testing.assert_allclose(a.boxes[CUP], (0.1, 0.1, 0.4, 0.4))
    for name in ("boxes", "confidence", "present"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.depth[CUP] == b.depth[CUP] == 3.0
    # ground truth follows the instance that decides success
    assert a.pixels[CUP] == 40 and b.pixels[CUP] == 900
    assert a.goal[CUP] == (a.pixels[CUP] >= 0.002 * 100 * 100 and a.distance[CUP] <= 1.5)


def test_noisy_rows_never_read_goals():
    noise = NoiseConfig(miss_prob=0.2, box_jitter=0.02, false_positive_rate=1.0, depth_noise=0.1,
                        small_miss_prob=0.5)
    out = []
    for near in (True, False):
        det = detect(*_frame(near))
        apply_noise(det, _frame(near)[2], noise, np.random.default_rng(3))
        out.append(det)
    assert out[0].goal[CUP] != out[1].goal[CUP]
    for name in OBSERVED:
        np.testing.assert_array_equal(getattr(out[0], name), getattr(out[1], name), err_msg=name)


def test_choose_rows_score_then_area_then_depth():
    labels = np.array([2, 2, 2, 5, -1, 5])
    scores = np.array([0.5, 0.9, 0.9, 0.3, 1.0, 0.3], np.float32)
    areas = np.array([0.5, 0.1, 0.2, 0.1, 0.9, 0.1], np.float32)
    depths = np.array([1.0, 1.0, 2.0, 4.0, 1.0, 3.0], np.float32)
    rows = choose_rows(labels, scores, areas, depths)
    assert rows[2] == 2  # highest score, then the larger area
    assert rows[5] == 5  # same score and area: the nearer
    assert (rows[[c for c in range(NUM_CATEGORIES) if c not in (2, 5)]] == -1).all()


def test_size_dependent_misses():
    noise = NoiseConfig(miss_prob=0.1, small_miss_prob=0.8)
    assert noise.miss_probability(0.0) == pytest.approx(0.1 + 0.9 * 0.8)
    assert noise.miss_probability(0.5) == pytest.approx(0.1, abs=1e-6)


# ---------------------------------------------------------------------- recipe and file record
def test_perception_is_a_recipe_field_and_legacy_files_keep_fingerprints():
    smoke = load_preset("smoke")
    assert smoke.perception == "oracle" and "perception" in smoke.to_dict()
    old = {k: v for k, v in smoke.to_dict().items() if k not in ("perception", "depth_noise", "small_miss_prob")}
    legacy = config_from_json(json.dumps(old))  # a build_config written before the field
    assert legacy.perception == LEGACY_PERCEPTION
    assert legacy.to_dict() == old and legacy.fingerprint() == _digest(old)  # its recorded fingerprints hold
    assert legacy.recipe_fingerprint() != smoke.recipe_fingerprint()  # never resumed or merged with new rows
    assert config_from_json(json.dumps(smoke.to_dict())) == smoke
    for mode in ("noisy", "learned"):
        assert replace(smoke, perception=mode, miss_prob=0.1 if mode == "noisy" else 0.0).recipe_fingerprint() \
            != smoke.recipe_fingerprint()


@pytest.mark.parametrize("changes, message", [
    ({"perception": "legacy"}, "describes files built before"),
    ({"perception": "sonar"}, "unknown perception 'sonar'"),
    ({"perception": "noisy"}, "needs a noise field above 0"),
    ({"miss_prob": 0.1}, "used by perception 'noisy' only"),
    ({"perception": "noisy", "depth_noise": 2.0}, "depth_noise must be between 0 and 1"),
])
def test_bad_perception_is_one_line(changes, message):
    with pytest.raises(CrgnavError, match=message):
        replace(BuildConfig(), **changes).validate()


def test_noise_flag_implies_noisy():
    from toolkit.offline.build import BuildDatasetConfig

    cfg = BuildDatasetConfig(noise="0.1,0.02,0.2").recipe()
    assert cfg.perception == "noisy" and cfg.miss_prob == 0.1
    assert BuildDatasetConfig(perception="learned").recipe().perception == "learned"


def test_file_record_and_legacy_reading():
    cfg = replace(BuildConfig(), perception="noisy", depth_noise=0.1)
    record = json.loads(perception_json(cfg))
    assert record["mode"] == "noisy" and record["rule"] == "score" and record["noise"]["depth_noise"] == 0.1
    assert perception_of({"perception": perception_json(cfg)}) == record
    legacy = perception_of({"noise": json.dumps({"enabled": True})})
    assert legacy == {"mode": "legacy", "rule": "success-first", "noise": True}
    assert contract_perception({"perception": perception_json(cfg)}) == {"mode": "noisy", "rule": "score"}
    with pytest.raises(CrgnavError, match="does not parse"):
        perception_of({"perception": "{"})


def test_realistic_preset_is_ithor_rooms_with_learned_perception():
    from toolkit.offline.presets import available_presets

    assert "realistic" in available_presets()
    realistic, standard, ithor = load_preset("realistic"), load_preset("standard"), load_preset("ithor")
    realistic.validate()

    def differ(a, b):
        da, db = a.to_dict(), b.to_dict()
        return {k for k in set(da) | set(db) if da.get(k) != db.get(k)}

    # the room sizes and the perception, nothing else: the same train and val splits and images;
    # standard alone has the 10 test rooms per type of its measured evaluation size
    assert differ(realistic, standard) == {"preset", "size_scale", "room_scales", "perception", "test_scenes"}
    assert differ(realistic, ithor) == {"preset", "perception"}
    assert realistic.perception == "learned" and realistic.scene_scale("bathroom") == ithor.scene_scale("bathroom")


# ---------------------------------------------------------------------- observation contract
def test_contract_refuses_other_perception_in_one_line(synthetic):
    import copy

    from toolkit.models.checkpoint import check_compatible, observation_contract

    def with_perception(mode, **extra):
        ds = copy.copy(synthetic)
        cfg = replace(BuildConfig(), perception=mode, **extra)
        detector = {"sha256": "abc"} if mode == "learned" else None
        ds.attrs = {**synthetic.attrs, "perception": perception_json(cfg, detector)}
        return ds

    oracle = with_perception("oracle")
    ckpt = {"model_config": {}, "observation_contract": observation_contract(oracle)}
    check_compatible(ckpt, oracle)
    with pytest.raises(CrgnavError) as err:
        check_compatible(ckpt, with_perception("learned"))
    line = str(err.value)
    assert "\n" not in line and "trained on oracle node rows, the dataset's are learned" in line
    assert "detector" in line
    noisy = {"model_config": {}, "observation_contract": observation_contract(with_perception("noisy", miss_prob=0.1))}
    check_compatible(noisy, with_perception("noisy", miss_prob=0.3))  # another noise level: same observations
    with pytest.raises(CrgnavError, match="legacy"):
        check_compatible(ckpt, synthetic)  # a file without a perception record: the legacy rows
    legacy_ckpt = {"model_config": {}, "observation_contract": {
        k: v for k, v in observation_contract(synthetic).items() if k != "perception"}}
    check_compatible(legacy_ckpt, oracle)  # a contract that predates perception is not checked on it


def test_contract_waives_perception_alone_when_asked(synthetic):
    import copy

    from toolkit.models.checkpoint import (
        check_compatible,
        observation_contract,
        perception_difference,
    )

    oracle = copy.copy(synthetic)
    oracle.attrs = {**synthetic.attrs, "perception": perception_json(BuildConfig())}
    ckpt = {"model_config": {}, "observation_contract": observation_contract(oracle)}
    learned = copy.copy(synthetic)
    learned.attrs = {**synthetic.attrs, "perception": perception_json(replace(BuildConfig(), perception="learned"),
                                                                       {"sha256": "abc"})}
    check_compatible(ckpt, learned, perception_shift=True)
    shift = perception_difference(ckpt, learned)
    assert shift["differs"] and shift["checkpoint"]["mode"] == "oracle" and shift["dataset"]["mode"] == "learned"
    assert not perception_difference(ckpt, oracle)["differs"]
    with pytest.raises(CrgnavError, match="--perception-shift"):
        check_compatible(ckpt, learned)  # refused by default, and the line names the way round it
    wider = {"model_config": {}, "observation_contract": {**ckpt["observation_contract"], "appearance_dim": 99}}
    with pytest.raises(CrgnavError, match="appearance_dim"):
        check_compatible(wider, learned, perception_shift=True)  # never the shapes


@pytest.mark.slow  # two evaluations through the CLI
def test_evaluate_perception_shift_scores_and_records_both(synthetic_dataset, tmp_path, capsys):
    from toolkit.cli import main
    from toolkit.offline.dataset import open_dataset
    from toolkit.testing import write_checkpoint, write_perception_copy

    oracle = write_perception_copy(synthetic_dataset, tmp_path / "oracle.h5", "oracle")
    noisy = write_perception_copy(synthetic_dataset, tmp_path / "noisy.h5", "noisy", miss_prob=0.2)
    ckpt = write_checkpoint(tmp_path / "bc.pt", open_dataset(oracle))
    args = ["evaluate", "--dataset", str(noisy), "--split", "test", "--agent", str(ckpt), "--resamples", "0"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "trained on oracle node rows, the dataset's are noisy" in err
    assert main([*args, "--perception-shift", "--json", str(tmp_path / "shift.json")]) == 0
    assert "scored on noisy ones (--perception-shift)" in capsys.readouterr().out
    record = json.loads((tmp_path / "shift.json").read_text())["perception"]
    assert record["differs"] and record["shift_allowed"]
    assert (record["checkpoint"]["mode"], record["dataset"]["mode"]) == ("oracle", "noisy")
    same = ["evaluate", "--dataset", str(oracle), "--split", "test", "--agent", str(ckpt), "--resamples", "0",
            "--json", str(tmp_path / "same.json")]
    assert main(same) == 0
    assert json.loads((tmp_path / "same.json").read_text())["perception"]["differs"] is False


# ---------------------------------------------------------------------- the learned detector
LEARNED = tiny_learned_recipe()


@pytest.mark.slow  # renders and trains twice
def test_detector_trains_on_training_rooms_only(cheap_detector, monkeypatch):
    rendered = []
    real = cheap_detector.sample_states

    def spy(cfg, room_type, seed, count, salt):
        rendered.append(seed)
        return real(cfg, room_type, seed, count, salt)

    monkeypatch.setattr(cheap_detector, "sample_states", spy)
    cfg = replace(LEARNED, train_scenes=3, val_scenes=2, test_scenes=2)
    rooms = cheap_detector.training_rooms(cfg)
    assert rooms and all(split == "train" for _, _, split, _ in rooms)
    from toolkit.offline.presets import scene_plan

    held_out = {seed for _, _, split, seed in scene_plan(cfg) if split != "train"}
    det = cheap_detector.train_detector(cfg)
    assert rendered and not set(rendered) & held_out
    assert all("_train_" in sid for sid in det.identity["train_scenes"])
    # the same recipe with other counts trains the same detector (rooms of a recipe are shared)
    again = cheap_detector.train_detector(replace(cfg, train_scenes=1, val_scenes=0))
    assert again.identity["sha256"] == det.identity["sha256"]


def test_decode_and_average_precision():
    from toolkit.offline.detector import BACKGROUND, average_precision, decode, match_frame

    prob = np.zeros((BACKGROUND + 1, 4, 4), np.float32)
    prob[BACKGROUND] = 1.0
    prob[:, 0, 0], prob[3, 0, 0] = 0.0, 0.9  # one cell of category 3
    prob[:, 2:, 2:], prob[3, 2:, 2:] = 0.0, 0.6  # a second region of category 3: doubled
    prob[:, 3, 0], prob[5, 3, 0] = 0.0, 0.2  # below the score threshold: not a candidate
    c = decode(prob, np.ones((8, 8), np.float32))
    assert c["labels"].tolist() == [3, 3] and c["scores"].tolist() == pytest.approx([0.9, 0.6])
    np.testing.assert_allclose(c["boxes"][1], (0.5, 0.5, 1.0, 1.0))
    truth = {"labels": np.array([3]), "boxes": np.array([[0.5, 0.5, 1.0, 1.0]], np.float32)}
    hits, found = match_frame(c, truth)
    assert hits.tolist() == [False, True] and found.tolist() == [True]
    assert average_precision(c["scores"], hits, 1) == pytest.approx(0.5)
    assert average_precision(np.array([0.9]), np.array([True]), 1) == pytest.approx(1.0)


@pytest.mark.slow  # trains a detector and builds two rooms, twice
def test_learned_build_resumes_bit_identically(cheap_detector, tmp_path):
    import h5py

    from toolkit.offline import build as build_mod
    from toolkit.offline.build import build_dataset
    from toolkit.offline.inspect import inspect_file
    from toolkit.offline.writer import write_dataset

    full = tmp_path / "full.h5"
    summary = build_dataset(LEARNED, full, workers=1, progress=False)
    quality = summary["detector"]["quality"]
    assert quality["split"] == "val" and 0 <= quality["mAP50"] <= 1 and "recall_by_size" in quality
    assert inspect_file(full)["valid"]
    with h5py.File(full, "r") as fh:
        record = json.loads(fh.attrs["perception"])
        assert record["mode"] == "learned" and record["rule"] == "score" and record["detector"]["sha256"]
        g = fh["scenes/bathroom_val_00"]
        label, score = g["candidates/label"][()], g["candidates/score"][()]
        present, conf = g["detections/present"][()], g["detections/confidence"][()]
        # each node row is its category's best candidate
        for s in range(len(label)):
            for c in range(NUM_CATEGORIES):
                mine = score[s][label[s] == c]
                assert present[s, c] == bool(len(mine)) and conf[s, c] == (mine.max() if len(mine) else 0)
    resumed = tmp_path / "resumed.h5"
    detector = cheap_detector.train_detector(LEARNED)

    class Interrupted:
        def __init__(self, source):
            self.source, self.produced = source, 0

        def __getattr__(self, name):
            return getattr(self.source, name)

        def scene(self, scene_id):
            self.produced += 1
            if self.produced == 2:
                raise KeyboardInterrupt
            return self.source.scene(scene_id)

    with pytest.raises(KeyboardInterrupt):
        write_dataset(Interrupted(build_mod.BuildSource(LEARNED, detector=detector)), resumed, workers=1,
                      progress=False)
    assert build_dataset(LEARNED, resumed, workers=1, progress=False)["built_now"] == 1
    with h5py.File(full, "r") as a, h5py.File(resumed, "r") as b:
        assert a.attrs["perception"] == b.attrs["perception"]
        for sid in a["scenes"]:
            for name, item in a["scenes"][sid].items():
                if isinstance(item, h5py.Dataset):
                    np.testing.assert_array_equal(item[()], b["scenes"][sid][name][()], err_msg=f"{sid}/{name}")


def test_detector_grid_and_pickle():
    """The network's grid is the one training labels (ceil(size / 4), odd sizes too), and a
    detector sent to a build worker (pickled) gives the same float16-rounded probabilities."""
    import pickle

    import torch

    from toolkit.offline.detector import BACKGROUND, STRIDE, CellDetector, network

    torch.manual_seed(0)
    state = {k: v.detach().numpy().copy() for k, v in network().state_dict().items()}
    det = CellDetector(state, {"sha256": "x"})
    rng = np.random.default_rng(0)
    for size in (32, 50, 128):
        rgb = rng.integers(0, 256, (3, size, size, 3), dtype=np.uint8)
        prob = det.probabilities(rgb, batch=2)
        side = -(-size // STRIDE)
        assert prob.shape == (3, BACKGROUND + 1, side, side)
        np.testing.assert_allclose(prob.sum(axis=1), 1.0, atol=1e-2)
        assert np.array_equal(prob, prob.astype(np.float16).astype(np.float32))
        again = pickle.loads(pickle.dumps(det))
        assert again._net is None and np.array_equal(again.probabilities(rgb, batch=2), prob)
