"""Datasets that grow: packed appearance storage, schema version 1 files, builds of one recipe
with more scenes (growing into OUT, ``--reuse``, merging builds of other counts)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from toolkit.cli import main
from toolkit.models.inputs import gather
from toolkit.offline import schema
from toolkit.offline.build import build_dataset
from toolkit.offline.dataset import open_dataset
from toolkit.offline.inspect import inspect_file
from toolkit.offline.packed import PackedRows, pack
from toolkit.offline.presets import BuildConfig, load_preset, scene_plan

ROOM = BuildConfig(preset="room", train_scenes=1, val_scenes=1, test_scenes=0, image_size=48,
                   size_scale=0.5, episodes_per_scene=4, room_types=("bathroom",))


def test_packed_rows_read_like_the_dense_array():
    rng = np.random.default_rng(0)
    present = rng.random((7, 22)) < 0.2
    dense = np.where(present[..., None], rng.random((7, 22, 5)), 0).astype(np.float16)
    packed = PackedRows.from_dense(dense, present)
    assert packed.shape == dense.shape and len(packed) == 7
    assert packed.rows.shape == (present.sum() + 1, 5)
    np.testing.assert_array_equal(packed.dense(), dense)
    np.testing.assert_array_equal(packed[3], dense[3])
    np.testing.assert_array_equal(packed[np.array([[6, 0], [2, 2]])], dense[np.array([[6, 0], [2, 2]])])
    dense[0, np.flatnonzero(~present[0])[0], 1] = 1.0  # a value where the category is absent
    with pytest.raises(ValueError, match="not zero"):
        pack(dense, present)


def _as_version_1(src, dst):
    """A copy of ``src`` as schema version 1 wrote it: dense appearance, no recipe fingerprint."""
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as fh:
        fh.attrs["schema_version"] = 1
        del fh.attrs["recipe_fingerprint"]
        for g in fh["scenes"].values():
            present = g["detections/present"][()]
            packed = g["detections/appearance"][()]
            dense = np.zeros((*present.shape, packed.shape[1]), np.float16)
            dense[present] = packed
            del g["detections/appearance"]
            g.create_dataset("detections/appearance", data=dense)
    return dst


def test_version_1_files_read_and_upgrade_to_the_same_observations(synthetic_dataset, tmp_path):
    with h5py.File(synthetic_dataset) as fh:
        g = next(iter(fh["scenes"].values()))
        assert g["detections/appearance"].shape == (g["detections/present"][()].sum(), 4)
    old = _as_version_1(synthetic_dataset, tmp_path / "v1.h5")
    a, b = open_dataset(synthetic_dataset), open_dataset(old)
    np.testing.assert_array_equal(a.appearance.dense(), b.appearance.dense())
    ids = np.array([[0, 3, -1], [5, 5, 9]])
    target = np.array([1, 2])
    for x, y in zip(gather(a, ids, target), gather(b, ids, target)):
        assert torch.equal(x, y)
    assert inspect_file(old)["valid"]
    upgraded = tmp_path / "v2.h5"
    assert main(["merge", str(old), "--out", str(upgraded)]) == 0
    with h5py.File(upgraded) as fh:
        assert int(fh.attrs["schema_version"]) == schema.SCHEMA_VERSION and "recipe_fingerprint" in fh.attrs
    np.testing.assert_array_equal(open_dataset(upgraded).appearance.dense(), a.appearance.dense())
    assert inspect_file(upgraded)["valid"]


def test_counts_do_not_change_a_recipe_or_its_scenes():
    big = replace(ROOM, train_scenes=5, preset="room-big")
    assert big.recipe_fingerprint() == ROOM.recipe_fingerprint()
    assert big.fingerprint() != ROOM.fingerprint()
    assert replace(ROOM, seed=1).recipe_fingerprint() != ROOM.recipe_fingerprint()
    small = {row[0]: row for row in scene_plan(ROOM)}
    assert all(small[row[0]] == row for row in scene_plan(big) if row[0] in small)
    wide = replace(ROOM, test_scenes=ROOM.test_scenes + 2)  # more test rooms: the first ones kept
    assert wide.recipe_fingerprint() == ROOM.recipe_fingerprint()
    test_rows = [row for row in scene_plan(wide) if row[2] == "test"]
    assert len(test_rows) == len([r for r in scene_plan(ROOM) if r[2] == "test"]) + 2 * len(ROOM.room_types)
    assert all(small[row[0]] == row for row in test_rows if row[0] in small)
    assert all(row in test_rows for row in small.values() if row[2] == "test")


def test_standard_dial_presets_share_standards_held_out_rooms():
    standard = load_preset("standard")
    for name, train in (("standard-96", 24), ("standard-384", 96), ("standard-1000", 250)):
        cfg = load_preset(name)
        assert cfg.train_scenes == train and cfg.recipe_fingerprint() == standard.recipe_fingerprint()
        held_out = [row for row in scene_plan(cfg) if row[2] != "train"]
        assert held_out == [row for row in scene_plan(standard) if row[2] != "train"]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("room") / "room.h5"
    build_dataset(ROOM, out, workers=1, progress=False)
    return out


def _scene_arrays(path) -> dict:
    out = {}
    with h5py.File(path) as fh:
        fh["scenes"].visititems(lambda name, obj: out.__setitem__(name, obj[()])
                                if isinstance(obj, h5py.Dataset) else None)
    return out


def test_a_bigger_build_builds_only_the_new_rooms(room, tmp_path):
    grown = tmp_path / "grown.h5"
    shutil.copy(room, grown)
    bigger = replace(ROOM, train_scenes=2, preset="room-big")
    summary = build_dataset(bigger, grown, workers=1, progress=False)
    assert summary["built_now"] == 1 and summary["scenes"] == 3
    before, after = _scene_arrays(room), _scene_arrays(grown)
    assert set(before) < set(after)
    for name, array in before.items():
        np.testing.assert_array_equal(array, after[name], err_msg=name)
    with h5py.File(grown) as fh:
        assert json.loads(fh.attrs["build_config"])["train_scenes"] == 2
        assert fh.attrs["config_fingerprint"] == bigger.fingerprint()
    # --reuse: a fresh output copies every room the other file has, builds none
    copy = tmp_path / "copy.h5"
    assert build_dataset(bigger, copy, progress=False, reuse=[grown])["built_now"] == 0
    after_copy = _scene_arrays(copy)
    for name, array in after.items():
        np.testing.assert_array_equal(array, after_copy[name], err_msg=name)
    # builds of one recipe with other counts merge: the file of the larger counts
    merged = tmp_path / "merged.h5"
    assert main(["merge", str(room), str(grown), "--out", str(merged)]) == 0
    with h5py.File(merged) as fh:  # the first file's preset name, the union's counts
        assert json.loads(fh.attrs["build_config"])["train_scenes"] == 2
        assert fh.attrs["recipe_fingerprint"] == ROOM.recipe_fingerprint()
    assert inspect_file(merged)["valid"]
    # a smaller build into the bigger file would drop rooms: refused
    with pytest.raises(Exception, match="outside this build's plan"):
        build_dataset(ROOM, grown, progress=False)
    with pytest.raises(Exception, match="different recipe"):
        build_dataset(replace(bigger, seed=4), tmp_path / "x.h5", progress=False, reuse=[grown])


def test_features_read_from_the_file_equal_the_loaded_ones(synthetic_dataset, monkeypatch):
    import pickle

    from toolkit.env import OfflineNavEnv
    from toolkit.offline.ondisk import FileRows

    memory = open_dataset(synthetic_dataset, features="memory")
    monkeypatch.setenv("CRGNAV_FEATURES", "file")
    disk = open_dataset(synthetic_dataset)
    assert isinstance(disk.features, FileRows) and disk.features.shape == memory.features.shape
    ids = np.array([[-1, 0, 7], [disk.num_states - 1, 3, 3]])
    for x, y in zip(gather(memory, ids, np.array([0, 1])), gather(disk, ids, np.array([0, 1]))):
        assert torch.equal(x, y)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(disk.features))[ids[1]], memory.features[ids[1]])
    np.testing.assert_array_equal(disk.features.dense(), memory.features)
    envs = [OfflineNavEnv(ds, split="val") for ds in (memory, disk)]
    obs = [env.reset(seed=3)[0] for env in envs]
    for _ in range(5):
        np.testing.assert_array_equal(obs[0]["features"], obs[1]["features"])
        obs = [env.step(0)[0] for env in envs]
    with pytest.raises(IndexError):
        disk.features[np.array([disk.num_states])]
    with pytest.raises(Exception, match="unknown features mode"):
        open_dataset(synthetic_dataset, features="gpu")


def test_file_rows_read_runs_and_keep_the_recent_rows(synthetic_dataset, monkeypatch):
    """Scattered, repeated, consecutive and padded-shape requests equal the in-memory rows,
    through the recent-rows cache and its eviction; rows read once are not read again."""
    memory = open_dataset(synthetic_dataset, features="memory").features
    rows = open_dataset(synthetic_dataset, features="file").features
    rows.recent_rows = 8  # smaller than most requests: eviction on every call
    reads = []
    real_read = rows._read
    monkeypatch.setattr(rows, "_read", lambda sets, states: reads.append(len(states)) or real_read(sets, states))
    rng = np.random.default_rng(0)
    n = len(memory)
    for trial in range(60):
        k = int(rng.integers(1, 30))
        ids = rng.integers(0, n, k) if trial % 2 else np.clip(int(rng.integers(0, n)) + np.arange(k), 0, n - 1)
        ids = ids.reshape(-1, 1) if trial % 3 == 0 else ids
        np.testing.assert_array_equal(rows[ids], memory[ids])
    assert len(rows._recent) == 8
    kept = np.array(list(rows._recent))
    reads.clear()
    np.testing.assert_array_equal(rows[kept[::-1]], memory[kept[::-1]])
    assert reads == []  # all from the recent rows
    got = rows[kept]
    got[:] = 0  # the caller's copy: the cache is untouched
    np.testing.assert_array_equal(rows[kept], memory[kept])


def _die(job):
    import os

    os._exit(3)


@pytest.mark.slow  # spawns a build worker
def test_a_dying_build_worker_is_an_error_not_a_hang(tmp_path):
    from toolkit.errors import CrgnavError
    from toolkit.offline.build import SceneTask, _run

    todo = [SceneTask(*row) for row in scene_plan(ROOM)]
    results, pool = _run(todo, ROOM, tmp_path, workers=2, build=_die)
    with pool, pytest.raises(CrgnavError, match="worker process died"):
        list(results)
