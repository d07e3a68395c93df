"""The dataset builder: transitions, distances, goals, resume, shards and validation."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from toolkit.cli import main
from toolkit.constants import (
    CRGNAV_CITATION,
    DATA_LICENSE,
    GRID_SIZE,
    LOOK_DOWN,
    LOOK_UP,
    MIN_TARGET_PIXEL_FRACTION,
    MOVE_AHEAD,
    MOVE_DELTAS,
    ROTATE_LEFT,
    ROTATE_RIGHT,
    SUCCESS_DISTANCE,
)
from toolkit.offline import build as build_mod
from toolkit.offline.build import build_dataset
from toolkit.offline.dataset import open_dataset
from toolkit.offline.graph import bfs_distances
from toolkit.offline.inspect import inspect_file
from toolkit.offline.presets import BuildConfig, load_preset

# the fingerprint of TINY, computed before builds described their files: describing a file
# (schema.SHARING_ATTRS, schema.DATASET_DESCRIPTIONS) must never change what it hashes. The
# recipe's perception is part of it; as read from a file built before recipes named one
# (perception "legacy"), TINY keeps the fingerprint of those files.
TINY_FINGERPRINT = "657afc92634e0874"
TINY_LEGACY_FINGERPRINT = "a4072ea1679f1641"
TINY = BuildConfig(preset="tiny", train_scenes=1, val_scenes=1, test_scenes=0, image_size=48,
                   size_scale=0.5, episodes_per_scene=6, room_types=("kitchen", "bathroom"))


# two bathrooms at 32 px (a train and a val room): the build that the resume, shard and
# rebuild tests repeat, a third of TINY's states at a smaller image
BATHROOMS = replace(TINY, preset="bathrooms", room_types=("bathroom",), image_size=32)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "tiny.h5"
    build_dataset(TINY, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def bathrooms(tmp_path_factory):
    out = tmp_path_factory.mktemp("bathrooms") / "bathrooms.h5"
    build_dataset(BATHROOMS, out, workers=1, progress=False)
    return out


def scene_content(path) -> dict:
    """Every dataset and attribute of every scene, for content comparison."""
    content = {}
    with h5py.File(path, "r") as fh:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                content[name] = obj[()]
        fh["scenes"].visititems(visit)
        for sid, g in fh["scenes"].items():
            content[f"{sid}@attrs"] = {k: str(v) for k, v in g.attrs.items()}
    return content


def assert_same_content(a, b):
    ca, cb = scene_content(a), scene_content(b)
    assert ca.keys() == cb.keys()
    for key in ca:
        if isinstance(ca[key], np.ndarray):
            np.testing.assert_array_equal(ca[key], cb[key], err_msg=key)
        else:
            assert ca[key] == cb[key], key


@pytest.mark.slow  # builds the tiny dataset
def test_file_is_valid_and_self_describing(tiny):
    info = inspect_file(tiny)
    assert info["valid"], info["problems"]
    assert info["scenes"] == 4 and info["splits"] == {"train": 2, "val": 2, "test": 0}
    with h5py.File(tiny, "r") as fh:
        assert fh.attrs["format"] == "crgnav-offline"
        assert json.loads(fh.attrs["backbone"])["weights"] == "random"
        assert json.loads(fh.attrs["build_config"])["image_size"] == 48
        # how to share it, and what each array holds, readable in h5dump or HDFView
        assert fh.attrs["license"] == DATA_LICENSE and fh.attrs["citation"] == CRGNAV_CITATION
        assert fh.attrs["config_fingerprint"] == TINY_FINGERPRINT == TINY.fingerprint()
        assert replace(TINY, perception="legacy").fingerprint() == TINY_LEGACY_FINGERPRINT
        g = fh["scenes/kitchen_val_00"]
        assert json.loads(g["states"].attrs["columns"]) == ["x", "z", "rotation", "horizon"]
        assert g["detections/depth"].attrs["units"] == "m" and "description" in g["episodes"].attrs


@pytest.mark.slow  # builds the tiny dataset
def test_rotate_left_then_right_returns(tiny):
    ds = open_dataset(tiny, load_observations=False)
    s = np.arange(ds.num_states)
    t = ds.transitions
    np.testing.assert_array_equal(t[t[s, ROTATE_LEFT], ROTATE_RIGHT], s)
    np.testing.assert_array_equal(t[t[s, ROTATE_RIGHT], ROTATE_LEFT], s)
    np.testing.assert_array_equal(ds.states[t[s, ROTATE_LEFT], 2], (ds.states[s, 2] - 45) % 360)
    up, down = ds.states[t[s, LOOK_UP]], ds.states[t[s, LOOK_DOWN]]
    assert (up[:, 3] == 0).all() and (down[:, 3] == 30).all()
    np.testing.assert_array_equal(up[:, :3], ds.states[:, :3])


@pytest.mark.slow  # builds the tiny dataset
def test_move_ahead_moves_exactly_one_grid_step(tiny):
    ds = open_dataset(tiny, load_observations=False)
    for scene in range(len(ds.scenes)):
        info = ds.scenes[scene]
        st = ds.states[info.offset : info.stop]
        free = {(round(x / GRID_SIZE), round(z / GRID_SIZE)) for x, z in st[:, :2]}
        nxt = ds.transitions[info.offset : info.stop, MOVE_AHEAD] - info.offset
        for i, (x, z, r, h) in enumerate(st):
            dx, dz = MOVE_DELTAS[int(r)]
            cell = (round(x / GRID_SIZE) + dx, round(z / GRID_SIZE) + dz)
            j = nxt[i]
            if j == i:
                corner = dx and dz and ((cell[0], round(z / GRID_SIZE)) not in free
                                        and (round(x / GRID_SIZE), cell[1]) not in free)
                assert cell not in free or corner
            else:
                np.testing.assert_allclose(st[j, :2] - st[i, :2], (dx * GRID_SIZE, dz * GRID_SIZE), atol=1e-5)
                assert tuple(st[j, 2:]) == (r, h)


@pytest.mark.slow  # builds the tiny dataset
def test_distance_equals_bfs_and_goals_are_distance_one(tiny):
    ds = open_dataset(tiny, load_observations=False)
    for info in ds.scenes:
        tr = ds.transitions[info.offset : info.stop] - info.offset
        goal = ds.goal[info.offset : info.stop]
        np.testing.assert_array_equal(ds.distance[info.offset : info.stop], bfs_distances(tr, goal))
        assert goal.any(axis=0).sum() >= 1


@pytest.mark.slow  # builds the tiny dataset
def test_goal_states_really_see_the_target(tiny):
    from toolkit.scenes import SceneSpec, SceneWorld

    ds = open_dataset(tiny, load_observations=False)
    rng = np.random.default_rng(0)
    size = int(ds.attrs["image_size"])
    for info in ds.scenes[:2]:
        spec = SceneSpec.from_json(info.spec)
        goal = ds.goal[info.offset : info.stop]
        pairs = np.argwhere(goal)
        with SceneWorld(spec, size) as world:
            for s, c in pairs[rng.choice(len(pairs), size=min(5, len(pairs)), replace=False)]:
                x, z, r, h = ds.states[info.offset + s]
                frame = world.render(float(x), float(z), int(r), int(h))
                mask = frame.category == c
                assert mask.sum() >= MIN_TARGET_PIXEL_FRACTION * size * size
                assert frame.distance[mask].min() <= SUCCESS_DISTANCE


class Interrupted:
    """A scene source that stops, as under Ctrl-C, at its ``at``-th scene."""

    def __init__(self, source, at: int):
        self.source, self.at, self.produced = source, at, 0

    def __getattr__(self, name):
        return getattr(self.source, name)

    def scene(self, scene_id: str):
        self.produced += 1
        if self.produced == self.at:
            raise KeyboardInterrupt
        return self.source.scene(scene_id)


@pytest.mark.slow  # builds two rooms
def test_interrupted_build_resumes_to_same_content(bathrooms, tmp_path):
    from toolkit.offline.writer import write_dataset

    out = tmp_path / "resumed.h5"
    with pytest.raises(KeyboardInterrupt):
        write_dataset(Interrupted(build_mod.BuildSource(BATHROOMS), at=2), out, workers=1, progress=False)
    assert inspect_file(out)["scenes"] == 1  # a valid file of the finished scene
    summary = build_dataset(BATHROOMS, out, workers=1, progress=False)
    assert summary["built_now"] == 1
    assert_same_content(bathrooms, out)
    assert not out.with_name(out.name + ".parts").exists()


@pytest.mark.slow  # builds three rooms
def test_shards_merge_to_the_full_build(bathrooms, tmp_path):
    a, b, merged = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "all.h5"
    build_dataset(BATHROOMS, a, shard=(1, 2), progress=False)
    build_dataset(BATHROOMS, b, shard=(2, 2), progress=False)
    assert main(["merge", str(a), str(b), "--out", str(merged)]) == 0
    assert_same_content(bathrooms, merged)
    other = tmp_path / "other.h5"
    build_dataset(replace(BATHROOMS, seed=1, val_scenes=0), other, progress=False)
    assert main(["merge", str(a), str(other), "--out", str(tmp_path / "bad.h5")]) == 2


@pytest.mark.slow  # builds two rooms
def test_rebuild_with_other_config_needs_force(tmp_path, capsys):
    out = tmp_path / "x.h5"
    cfg = replace(BATHROOMS, val_scenes=0)
    build_dataset(cfg, out, progress=False)
    with pytest.raises(Exception, match="different recipe"):
        build_dataset(replace(cfg, seed=3), out, progress=False)
    assert build_dataset(replace(cfg, seed=3), out, force=True, progress=False)["built_now"] == 1


def _run_cli(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.slow  # builds the tiny dataset
def test_inspect_rejects_bad_files(tiny, tmp_path, capsys):
    code, out, _ = _run_cli(["inspect", str(tiny), "--json"], capsys)
    info = json.loads(out)
    assert code == 0 and info["valid"] and info["scenes"] == 4 and info["problems"] == []
    assert {"schema_version", "states", "splits", "room_types"} <= info.keys()

    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(tiny.read_bytes()[: tiny.stat().st_size // 2])
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as fh:
        fh["x"] = np.arange(3)
    future = tmp_path / "future.h5"
    future.write_bytes(tiny.read_bytes())
    with h5py.File(future, "a") as fh:
        fh.attrs["schema_version"] = 99
    for bad in (truncated, text, foreign, future, tmp_path / "missing.h5"):
        code, _, err = _run_cli(["inspect", str(bad)], capsys)
        assert code == 2, bad
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err

    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(tiny.read_bytes())
    with h5py.File(corrupt, "a") as fh:
        sid = sorted(fh["scenes"])[0]
        d = fh["scenes"][sid]["distance"]
        d[0, :] = 7
    code, out, _ = _run_cli(["inspect", str(corrupt), "--json"], capsys)
    info = json.loads(out)
    assert code == 1 and not info["valid"] and any("BFS" in p or "distance" in p for p in info["problems"])


@pytest.mark.parametrize("argv", [
    ["build-dataset", "--preset", "nope"],
    ["build-dataset", "--shard", "3/2"],
    ["build-dataset", "--shard", "x"],
    ["build-dataset", "--seed", "-1"],
    ["build-dataset", "--image-size", "4"],
    ["build-dataset", "--backbone", "/no/such/weights.pt"],
    ["build-dataset", "--noise", "a,b"],
])
def test_build_bad_input_is_one_line(argv, tmp_path, capsys):
    code, _, err = _run_cli([*argv, "--out", str(tmp_path / "o.h5")], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o.h5").exists()


def test_absurd_scene_counts_are_refused_up_front_with_estimates(tmp_path, capsys):
    """``--train-scenes 100000000`` was accepted and listed its plan for ever."""
    code, _, err = _run_cli(["build-dataset", "--train-scenes", "100000000", "--out", str(tmp_path / "o.h5")], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "400,000,008 scenes" in err and "at most 100,000" in err
    assert "states" in err and " PB of disk" in err and "years on" in err
    assert not list(tmp_path.iterdir())
    from toolkit.offline.presets import load_preset

    load_preset("standard-1000").validate()  # the largest shipped recipe is far below the bound


def _build_options(argv):
    from toolkit.cliconfig import OneLineParser

    parser = OneLineParser(prog="toolkit build-dataset")
    build_mod.add_arguments(parser)
    return build_mod.config_from_args(parser.parse_args(argv))


def test_build_dataset_options_come_from_flags_and_a_config_file(tmp_path, capsys):
    config = tmp_path / "build.toml"
    config.write_text('preset = "standard"\ntrain_scenes = 12\nreuse = ["a.h5", "b.h5"]\nworkers = 1\n'
                      "keep_images = true\n")
    options = _build_options(["--config", str(config), "--train-scenes", "7"])  # the flag wins
    recipe = options.recipe()
    assert (recipe.preset, recipe.train_scenes, recipe.keep_images) == ("standard", 7, True)
    wide = _build_options(["--preset", "standard", "--test-scenes", "10"]).recipe()  # more test rooms only
    assert (wide.train_scenes, wide.val_scenes, wide.test_scenes) == (6, 2, 10)
    assert wide.recipe_fingerprint() == load_preset("standard").recipe_fingerprint()
    assert _build_options(["--preset", "standard", "--val-scenes", "3"]).recipe().val_scenes == 3
    assert options.reuse == ("a.h5", "b.h5") and options.out_path(recipe) == Path("datasets/build/standard.h5")
    assert _build_options(["--no-keep-images"]).recipe().keep_images is False
    assert _build_options([]).recipe() == load_preset("smoke")  # every default is the recipe's
    for text, needle in (("image_size = 4", "image_size must be at least 32"),
                         ("train_scenes = 100000000", "at most 100,000"), ("shard = '3/2'", "bad shard spec"),
                         ("seed = -1", "seed must be at least 0"), ("colour = 1", "unknown keys colour")):
        config.write_text(text + "\n")
        code, _, err = _run_cli(["build-dataset", "--config", str(config), "--out", str(tmp_path / "o.h5")], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["build.toml"]


def test_the_finite_check_finds_the_first_bad_state_block_by_block(monkeypatch):
    from toolkit.offline import validate

    monkeypatch.setattr(validate, "FINITE_CHECK_BYTES", 3 * 8)  # 3 rows of 8 values per block
    array = np.zeros((10, 2, 4), np.float16)
    assert validate._first_non_finite_state(array) is None
    array[7, 1, 2] = np.inf
    array[8, 0, 0] = np.nan
    assert validate._first_non_finite_state(array) == 7
    array[1, 0, 3] = np.nan
    assert validate._first_non_finite_state(array) == 1


def _chunks(path) -> dict:
    """Every stored chunk of every dataset, as its raw bytes (compressed, with its checksum)."""
    out = {}
    with h5py.File(path, "r") as fh:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and obj.chunks:
                for i in range(obj.id.get_num_chunks()):
                    info = obj.id.get_chunk_info(i)
                    out[(name, info.chunk_offset)] = obj.id.read_direct_chunk(info.chunk_offset)[1]
        fh.visititems(visit)
    return out


def test_describing_a_file_changes_no_checksum_fingerprint_or_reader(tmp_path, monkeypatch):
    """The same file written the way it was before files were described (no license or
    citation, no dataset attributes) and as now: byte-identical chunks (data and fletcher32
    checksums), identical fingerprints, identical arrays for every reader; the new file
    has the attributes, the old one passes inspect and opens as it did."""
    from toolkit.offline import schema
    from toolkit.testing import write_synthetic_dataset

    new = write_synthetic_dataset(tmp_path / "new.h5")
    with monkeypatch.context() as m:
        m.setattr(schema, "describe_scene", lambda group: None)
        old = write_synthetic_dataset(tmp_path / "old.h5", sharing=False)
    assert _chunks(old) == _chunks(new) and len(_chunks(new)) > 50
    with h5py.File(old, "r") as a, h5py.File(new, "r") as b:
        for key in ("config_fingerprint", "recipe_fingerprint", "build_config"):
            assert a.attrs[key] == b.attrs[key]
        assert "license" not in a.attrs and b.attrs["license"] == DATA_LICENSE
        assert not a["scenes/kitchen_val_0/goal"].attrs and not a["scenes/kitchen_val_0/episodes"].attrs
        goal = b["scenes/kitchen_val_0/goal"].attrs
        assert json.loads(goal["columns"])[0] == "AlarmClock" and "Done succeeds" in goal["description"]
    for path in (old, new):
        assert inspect_file(path)["valid"]
    a, b = open_dataset(old), open_dataset(new)
    assert a.fingerprint == b.fingerprint
    for name in ("states", "transitions", "goal", "distance", "nodes", "features", "appearance_rows"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_merge_describes_the_scenes_of_an_older_file_without_touching_its_data(tmp_path, monkeypatch):
    from toolkit.offline import schema
    from toolkit.testing import write_synthetic_dataset

    with monkeypatch.context() as m:
        m.setattr(schema, "describe_scene", lambda group: None)
        old = write_synthetic_dataset(tmp_path / "old.h5", sharing=False)
    assert main(["merge", str(old), "--out", str(tmp_path / "merged.h5"), "--quick"]) == 0
    merged = tmp_path / "merged.h5"
    assert _chunks(merged) == _chunks(old)
    with h5py.File(merged, "r") as fh:
        assert fh["scenes/bedroom_test_0/visibility/distance"].attrs["units"] == "m"
        assert "license" not in fh.attrs  # an old file's terms are not invented on the way
