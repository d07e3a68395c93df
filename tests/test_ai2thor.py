"""AI2-THOR offline interop: a hand-written scene folder (written from the format as the
reference loaders read it, independent of the exporter), export -> import round trips, a
reference-style loader on an exported folder, the restricted episode unpickler, bad folders
as one error line, and scoring a crgnav checkpoint on an imported dataset."""

from __future__ import annotations

import json
import os
import pickle
import pickletools
from pathlib import Path

import h5py
import networkx as nx
import numpy as np
import pytest
import torch

from toolkit.cli import main
from toolkit.constants import CATEGORY_INDEX, DONE, LOOK_DOWN, LOOK_UP, MOVE_AHEAD
from toolkit.errors import CrgnavError
from toolkit.interop.ai2thor import format as F
from toolkit.offline.dataset import open_dataset
from toolkit.offline.inspect import inspect_file

SMALL = dict(d_model=32, heads=2, layers=1, hidden=32, ffn_dim=32, bc_hidden=32, baseline_dim=32,
             precision="fp32", seq_len=2)

# ---------------------------------------------------------------------- the hand-written fixture
# FloorPlan21 (kitchen, val): A --MoveAhead--> B --LookDown--> C --LookUp--> B; the fridge is
# visible from C only. Negative x as in AI2-THOR's own coordinates.
A, B, C = "-0.25|1.00|0|0", "-0.25|1.25|0|0", "-0.25|1.25|0|30"
FRIDGE = "Fridge|-00.25|+00.00|+01.75"
FRIDGE_C = CATEGORY_INDEX["Fridge"]
SINK_C = CATEGORY_INDEX["Sink"]
# FloorPlan1 (kitchen, train): Faster R-CNN rows, the older visibility-map name, networkx 3's key.
D, E, G = "1.00|2.00|90|0", "1.25|2.00|90|0", "1.00|2.00|135|0"


def _h5(path: Path, items: dict) -> None:
    with h5py.File(path, "w") as fh:
        for key, value in items.items():
            fh.create_dataset(key, data=value)


def _glove(category: str) -> np.ndarray:
    out = np.zeros((60, 1))
    out[F.CLASSES_60.index(category)] = 1
    return out


def write_fixture(root: Path) -> Path:
    """Two scene folders and a test_val_split folder, written the way the AI2-THOR dumps are."""
    fp21 = root / "FloorPlan21"
    fp21.mkdir(parents=True)
    graph = {"directed": True, "multigraph": False, "graph": {},
             "nodes": [{"id": k} for k in (B, A, C)],  # not in grid order: the importer orders states
             "links": [{"source": A, "target": B}, {"source": B, "target": C}, {"source": C, "target": B}]}
    (fp21 / "graph.json").write_text(json.dumps(graph))
    (fp21 / "grid.json").write_text(json.dumps([{"x": -0.25, "y": 0.9, "z": 1.0}, {"x": -0.25, "y": 0.9, "z": 1.25}]))
    (fp21 / "visible_object_map_1.5.json").write_text(json.dumps({FRIDGE: [C], "Mug|-00.20|+00.90|+01.50": [B]}))
    _h5(fp21 / "resnet18_featuremap.hdf5", {A: np.full((512, 7, 7), 1.0, np.float32),
                                            B: np.full((1, 512, 7, 7), 2.0, np.float32),  # some dumps keep the batch axis
                                            C: np.full((512, 7, 7), 3.0, np.float32)})
    det = {k: np.zeros((100, 264), np.float32) for k in (A, B, C)}
    det[C][0, :256], det[C][0, 256], det[C][0, 257], det[C][0, 260:] = 0.25, 0.4, 9, (0, 0, 30, 30)
    det[C][1, :256], det[C][1, 256], det[C][1, 257], det[C][1, 260:] = 0.5, 0.9, 9, (30, 60, 150, 240)
    det[C][2, 256], det[C][2, 257] = 0.8, 23  # DETR's "no object" label: not a category
    det[B][5, :256], det[B][5, 256], det[B][5, 257], det[B][5, 260:] = 0.125, 0.7, SINK_C + 1, (0, 0, 300, 150)
    _h5(fp21 / "detr_features_22cls.hdf5", det)
    (fp21 / "optimal_action.json").write_text(json.dumps({A: {"Fridge": 0}, B: {"Fridge": 4}, C: {"Fridge": 5}}))

    fp1 = root / "FloorPlan1"
    fp1.mkdir()
    graph1 = {"directed": True, "multigraph": False, "graph": {}, "nodes": [{"id": k} for k in (D, E, G)],
              "edges": [{"source": D, "target": E}, {"source": D, "target": G}, {"source": G, "target": D}]}
    (fp1 / "graph.json").write_text(json.dumps(graph1))
    (fp1 / "grid.json").write_text(json.dumps([{"x": 1.0, "y": 0.9, "z": 2.0}, {"x": 1.25, "y": 0.9, "z": 2.0}]))
    (fp1 / "visible_object_map.json").write_text(json.dumps({"Sink|+01.50|+00.80|+02.00": [E]}))
    _h5(fp1 / "resnet18_featuremap.hdf5", {k: np.zeros((512, 7, 7), np.float32) for k in (D, E, G)})
    frcnn = {k: np.zeros((22, 517), np.float32) for k in (D, E, G)}
    frcnn[E][SINK_C, :512], frcnn[E][SINK_C, 512:516], frcnn[E][SINK_C, 516] = 0.5, (150, 150, 300, 300), 0.8
    _h5(fp1 / "det_feature_22_cates.hdf5", frcnn)

    split = root / "test_val_split"
    split.mkdir()
    episodes = [
        {"scene": "FloorPlan21", "state": A, "goal_object_type": "Fridge", "task_data": [FRIDGE], "glove_embedding": _glove("Fridge")},
        {"scene": "FloorPlan21", "state": C, "goal_object_type": "Fridge", "task_data": [FRIDGE], "glove_embedding": _glove("Fridge")},
        {"scene": "FloorPlan25", "state": A, "goal_object_type": "Fridge", "task_data": [], "glove_embedding": _glove("Fridge")},
        {"scene": "FloorPlan21", "state": "9.00|9.00|0|0", "goal_object_type": "Fridge", "task_data": [], "glove_embedding": _glove("Fridge")},
        {"scene": "FloorPlan21", "state": A, "goal_object_type": "Mug", "task_data": [], "glove_embedding": _glove("Mug")},
        {"scene": "FloorPlan21", "state": A, "goal_object_type": "Sink", "task_data": [], "glove_embedding": _glove("Sink")},
    ]
    with open(split / "kitchen_val_22.pkl", "wb") as fh:
        pickle.dump(episodes, fh, protocol=3)  # the reference files are protocol 3
    return root


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory) -> Path:
    return write_fixture(tmp_path_factory.mktemp("thor") / "data")


def test_hand_written_scene_imports_as_the_reference_controller_reads_it(fixture_dir, tmp_path, capsys):
    out = tmp_path / "fp21.h5"
    assert main(["import-ai2thor", str(fixture_dir), "--out", str(out), "--scenes", "21", "--no-progress",
                 "--episodes", str(fixture_dir / "test_val_split")]) == 0
    printed = capsys.readouterr().out
    assert "kept 2" in printed and "scene not imported 1" in printed and "start state not in the graph 1" in printed
    assert "unknown target category 1" in printed and "target unreachable 1" in printed
    ds = open_dataset(out)
    (scene,) = ds.scenes
    assert (scene.scene_id, scene.room_type, scene.split) == ("FloorPlan21", "kitchen", "val")
    np.testing.assert_array_equal(ds.states, [[-0.25, 1.0, 0, 0], [-0.25, 1.25, 0, 0], [-0.25, 1.25, 0, 30]])
    t = ds.transitions
    assert t[0, MOVE_AHEAD] == 1 and t[1, LOOK_DOWN] == 2 and t[2, LOOK_UP] == 1
    assert t[1, MOVE_AHEAD] == 1 and t[0, LOOK_DOWN] == 0  # no neighbour: the agent stays
    assert (t[:, 1:3] == np.arange(3)[:, None]).all()  # no rotated states in the graph
    assert ds.goal[:, FRIDGE_C].tolist() == [False, False, True] and ds.goal.sum() == 1
    assert ds.distance[:, FRIDGE_C].tolist() == [3, 2, 1] and (ds.distance[:, SINK_C] == -1).all()
    assert ds.features.shape == (3, 512, 7, 7) and ds.features[:, 0, 0, 0].tolist() == [1, 2, 3]
    # the top-scoring Fridge row; label 23 is not a category; boxes from 300 px pixels to [0, 1]
    assert ds.present[2].tolist() == [c == FRIDGE_C for c in range(22)]
    np.testing.assert_allclose(ds.nodes[2, FRIDGE_C, :5], [0.1, 0.2, 0.5, 0.8, 0.9], rtol=1e-6)
    assert ds.appearance.shape == (3, 22, 256) and (ds.appearance[2, FRIDGE_C] == 0.5).all()
    assert ds.present[1, SINK_C] and (ds.appearance[1, SINK_C] == 0.125).all() and not ds.present[0].any()
    np.testing.assert_array_equal(ds.episodes["val"][:, 1:], [[0, FRIDGE_C, 3], [2, FRIDGE_C, 1]])
    info = inspect_file(out)
    assert info["valid"], info["problems"]  # horizon-30 and at-goal starts are the source's own


def test_faster_rcnn_rows_networkx3_graph_and_older_visibility_name(fixture_dir, tmp_path):
    out = tmp_path / "fp1.h5"
    assert main(["import-ai2thor", str(fixture_dir), "--out", str(out), "--scenes", "FloorPlan1", "--no-progress"]) == 0
    ds = open_dataset(out)
    assert (ds.scenes[0].room_type, ds.scenes[0].split) == ("kitchen", "train")
    np.testing.assert_array_equal(ds.states[:, 2], [90, 135, 90])  # grid order, then rotation: D, G, E
    assert ds.appearance_dim == 512 and ds.present.sum() == 1 and ds.present[2, SINK_C]
    np.testing.assert_allclose(ds.nodes[2, SINK_C, :5], [0.5, 0.5, 1.0, 1.0, 0.8], rtol=1e-6)
    assert ds.transitions[0, MOVE_AHEAD] == 2 and ds.transitions[0, 2] == 1 and ds.transitions[1, 1] == 0
    assert ds.distance[:, SINK_C].tolist() == [2, 3, 1]


def test_val_scene_without_fixed_episodes_gets_crgnavs(fixture_dir, tmp_path, capsys):
    out = tmp_path / "drawn.h5"
    assert main(["import-ai2thor", str(fixture_dir), "--out", str(out), "--scenes", "FloorPlan21",
                 "--episodes-per-scene", "4", "--no-progress"]) == 0
    assert "drawn by crgnav's rule 4" in capsys.readouterr().out
    ep = open_dataset(out).episodes["val"]
    ds = open_dataset(out)
    assert len(ep) == 4 and set(ep[:, 1]) <= {0, 1}  # A and B: horizon 0, not at the goal
    np.testing.assert_array_equal(ep[:, 3], ds.distance[ep[:, 1], ep[:, 2]])


def test_import_resumes_and_reports_up_to_date(fixture_dir, tmp_path, capsys):
    out = tmp_path / "r.h5"
    args = ["import-ai2thor", str(fixture_dir), "--out", str(out), "--scenes", "21", "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 0
    assert "up to date" in capsys.readouterr().out
    assert main([*args, "--seed", "3"]) == 2  # another config: refused, like build-dataset
    assert "different config" in capsys.readouterr().err


# ---------------------------------------------------------------------- episode pickles
class _Exploit:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_restricted_unpickler_refuses_code_without_running_it(tmp_path, fixture_dir, capsys):
    marker = tmp_path / "ran"
    bad = tmp_path / "split"
    bad.mkdir()
    (bad / "kitchen_val_22.pkl").write_bytes(pickle.dumps([{"scene": "FloorPlan21", "state": A,
                                                            "goal_object_type": "Fridge", "x": _Exploit(marker)}]))
    with pytest.raises(CrgnavError, match=r"refusing to unpickle (posix|os|nt)\.system"):
        F.load_episodes(bad / "kitchen_val_22.pkl")
    rc = main(["import-ai2thor", str(fixture_dir), "--out", str(tmp_path / "x.h5"), "--episodes", str(bad), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "refusing to unpickle" in err
    assert not marker.exists()


def test_reference_pickle_globals_load(tmp_path):
    """The HOZ/VTNet files name numpy 1.x's ``numpy.core.multiarray._reconstruct``."""
    episodes = [{"scene": "FloorPlan25", "glove_embedding": _glove("LightSwitch"), "goal_object_type": "LightSwitch",
                 "task_data": ["LightSwitch|-00.62|+01.38|+03.00"], "state": "-1.25|2.75|135|0"}]
    blob = pickle.dumps(episodes, protocol=3).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert b"cnumpy.core.multiarray\n_reconstruct\n" in blob
    (tmp_path / "e.pkl").write_bytes(blob)
    (ep,) = F.load_episodes(tmp_path / "e.pkl")
    assert ep["glove_embedding"].shape == (60, 1) and ep["glove_embedding"][27, 0] == 1
    (tmp_path / "bad.pkl").write_bytes(pickle.dumps({"scene": 1}))
    with pytest.raises(CrgnavError, match="expected a list"):
        F.load_episodes(tmp_path / "bad.pkl")


def test_written_pickles_name_only_globals_every_numpy_resolves(tmp_path):
    F.dump_episodes(tmp_path / "e.pkl", [{"scene": "FloorPlan21", "state": A, "goal_object_type": "Fridge",
                                          "glove_embedding": F.glove_one_hot("Fridge")}])
    blob = (tmp_path / "e.pkl").read_bytes()
    names = {arg for op, arg, _ in pickletools.genops(blob) if op.name in ("GLOBAL", "STACK_GLOBAL")}
    assert names == {"numpy ndarray", "numpy dtype"} and blob[:2] == b"\x80\x03"
    (ep,) = F.load_episodes(tmp_path / "e.pkl")
    assert ep["glove_embedding"].dtype == np.float64 and ep["glove_embedding"][F.CLASSES_60.index("Fridge"), 0] == 1


# ---------------------------------------------------------------------- bad folders
def _break(root: Path, case: str) -> list[str]:
    fp = root / "FloorPlan21"
    if case == "missing graph":
        (fp / "graph.json").unlink()
    elif case == "graph not json":
        (fp / "graph.json").write_text("{nodes: ")
    elif case == "graph not node-link":
        (fp / "graph.json").write_text(json.dumps({"nodes": [{"name": 1}], "links": []}))
    elif case == "off-grid rotation":
        g = json.loads((fp / "graph.json").read_text())
        g["nodes"].append({"id": "0.00|0.00|30|0"})
        (fp / "graph.json").write_text(json.dumps(g))
    elif case == "feature missing a state":
        with h5py.File(fp / "resnet18_featuremap.hdf5", "a") as fh:
            del fh[B]
    elif case == "detections wrong width":
        with h5py.File(fp / "detr_features_22cls.hdf5", "a") as fh:
            del fh[A]
            fh.create_dataset(A, data=np.zeros((100, 200)))
    elif case == "no detections":
        (fp / "detr_features_22cls.hdf5").unlink()
    elif case == "no visibility":
        (fp / "visible_object_map_1.5.json").unlink()
    elif case == "unknown scene":
        return ["--scenes", "FloorPlan31"]
    elif case in IMPORT_VALUES:
        IMPORT_VALUES[case][0](root, fp)
    return ["--scenes", "FloorPlan21"]


def _set_entry(path: Path, key: str, value) -> None:
    with h5py.File(path, "a") as fh:
        del fh[key]
        if isinstance(value, str):
            fh.create_group(key)  # an entry that is a group, not an array
        else:
            fh.create_dataset(key, data=value)


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text()) if path.is_file() else None
    path.write_text(json.dumps(edit(data)))


def _add_node(fp: Path, key: str) -> None:
    """A graph node with its feature and detection entries (so only the key itself is wrong)."""
    _edit_json(fp / "graph.json", lambda g: {**g, "nodes": [*g["nodes"], {"id": key}]})
    for name, value in (("resnet18_featuremap.hdf5", np.zeros((512, 7, 7))), ("detr_features_22cls.hdf5", np.zeros((100, 264)))):
        with h5py.File(fp / name, "a") as fh:
            fh.create_dataset(key, data=value)


def _empty_features(fp: Path) -> None:
    for key in (A, B, C):
        _set_entry(fp / "resnet18_featuremap.hdf5", key, np.zeros((512, 0, 7), np.float32))


EXPORT = {"format": "crgnav-ai2thor-export", "appearance_dim": 256, "attrs": {"image_size": 300}, "scenes": {}}
LEARNED_EXPORT = {"detr_rows": "candidates",
                  "attrs": {"image_size": 300, "perception": json.dumps({"mode": "learned", "rule": "score"})}}
SCENE = {"scene_id": "kitchen_val_07", "seed": 3, "spec": "{}"}


def _export_json(root: Path, **fields) -> None:
    (root / "crgnav.json").write_text(json.dumps({k: v for k, v in {**EXPORT, **fields}.items() if v is not None}))


def _candidate_rows(count: int, weak_depth: float = 0.0) -> np.ndarray:
    """``count`` Fridge rows of a crgnav learned export, the first the strongest; the last
    has box depth ``weak_depth``."""
    rows = np.zeros((100, 264), np.float32)
    rows[:count, 256], rows[:count, 257], rows[:count, 260:] = np.linspace(0.9, 0.5, count), 9, (0, 0, 30, 30)
    rows[count - 1, 258] = weak_depth
    return rows


def _scene_json(fp: Path, info) -> None:
    (fp / "crgnav_scene.json").write_text(json.dumps(info))


def _without(d: dict, key: str) -> dict:
    return {k: v for k, v in d.items() if k != key}


F21 = "FloorPlan21: resnet18_featuremap.hdf5 entry"
DET21 = "FloorPlan21: detr_features_22cls.hdf5 entry"
# case -> (how to break the fixture, what the one error line says). Values that became inf,
# scores above 1 and complex features were written to a file reported as written (exit 0);
# malformed crgnav.json / crgnav_scene.json fields, list-valued visibility entries and
# string, group or empty feature entries were an internal error (exit 70).
IMPORT_VALUES = {
    "features beyond float16": (lambda root, fp: _set_entry(fp / "resnet18_featuremap.hdf5", A,
                                                             np.full((512, 7, 7), 1e6, np.float32)),
                                f"{F21} {A}: the feature map holds values beyond the dataset's float16"),
    "int64 features of 2^40": (lambda root, fp: _set_entry(fp / "resnet18_featuremap.hdf5", A,
                                                            np.full((512, 7, 7), 2**40, np.int64)),
                               f"{F21} {A}: the feature map holds values beyond"),
    "complex features": (lambda root, fp: _set_entry(fp / "resnet18_featuremap.hdf5", A,
                                                      np.ones((512, 7, 7), np.complex64)),
                         f"{F21} {A} holds complex64 values, not real numbers"),
    "string features": (lambda root, fp: _set_entry(fp / "resnet18_featuremap.hdf5", A, np.array([b"x"] * 4)),
                        f"{F21} {A} holds |S1 values, not real numbers"),
    "group features": (lambda root, fp: _set_entry(fp / "resnet18_featuremap.hdf5", A, "group"),
                       f"{F21} {A} is a group, not an array"),
    "empty features": (lambda root, fp: _empty_features(fp), f"{F21} {A} is empty"),
    "DETR appearance beyond float16": (
        lambda root, fp: _set_entry(fp / "detr_features_22cls.hdf5", C,
                                    np.concatenate([np.full((1, 256), 1e6), [[0.9, 9, 0, 0, 30, 60, 150, 240]]], 1)),
        f"{DET21} {C}: the appearance holds values beyond the dataset's float16"),
    "confidence of 5": (
        lambda root, fp: _set_entry(fp / "detr_features_22cls.hdf5", C,
                                    np.concatenate([np.zeros((1, 256)), [[5, 9, 0, 0, 30, 60, 150, 240]]], 1)),
        f"{DET21} {C}: a detection score of 5 is outside [0, 1]"),
    "inf state key": (lambda root, fp: _add_node(fp, "inf|0.25|0|0"), "'inf|0.25|0|0' holds a value that is not a finite"),
    "nan state key": (lambda root, fp: _add_node(fp, "nan|0.25|0|0"), "'nan|0.25|0|0' holds a value that is not a finite"),
    "two keys of one pose": (lambda root, fp: _add_node(fp, "-0.250|1.001|0|0"),
                             f"FloorPlan21: graph.json: state keys '{A}' and '-0.250|1.001|0|0' are one pose"),
    "visibility of lists": (lambda root, fp: _edit_json(fp / "visible_object_map_1.5.json", lambda v: {FRIDGE: [[C]]}),
                            f"visible_object_map_1.5.json: '{FRIDGE}' must map to a list of state keys"),
    "visibility of dicts": (lambda root, fp: _edit_json(fp / "visible_object_map_1.5.json", lambda v: {FRIDGE: [{}]}),
                            f"visible_object_map_1.5.json: '{FRIDGE}' must map to a list of state keys"),
    "appearance_dim -1": (lambda root, fp: _export_json(root, appearance_dim=-1),
                          "crgnav.json: field 'appearance_dim' must be a whole number between 1 and 256, got -1"),
    "appearance_dim abc": (lambda root, fp: _export_json(root, appearance_dim="abc"),
                           "crgnav.json: field 'appearance_dim' must be a whole number"),
    "attrs 5": (lambda root, fp: _export_json(root, attrs=5), "crgnav.json: field 'attrs' must be an object"),
    "no image_size": (lambda root, fp: _export_json(root, attrs={}), "crgnav.json: field 'attrs.image_size' is missing"),
    "export a list": (lambda root, fp: (root / "crgnav.json").write_text("[1, 2]"), "is not a crgnav export description"),
    "export scenes 5": (lambda root, fp: _export_json(root, scenes=5), "crgnav.json: field 'scenes' must be an object"),
    "detr_rows x": (lambda root, fp: _export_json(root, detr_rows="x"),
                    "crgnav.json: field 'detr_rows' must be 'categories' or 'candidates', got 'x'"),
    "candidates of oracle perception": (lambda root, fp: _export_json(root, detr_rows="candidates"),
                                        "field 'detr_rows' is 'candidates' but 'attrs.perception' is not learned"),
    "17 candidates": (lambda root, fp: (_export_json(root, **LEARNED_EXPORT),
                                        _set_entry(fp / "detr_features_22cls.hdf5", C, _candidate_rows(17))),
                      f"{DET21} {C} holds 17 detections; a crgnav export of learned perception holds at most 16"),
    "a candidate's depth below 0": (lambda root, fp: (_export_json(root, **LEARNED_EXPORT),
                                                      _set_entry(fp / "detr_features_22cls.hdf5", C, _candidate_rows(2, -1))),
                                    f"{DET21} {C}: a box depth of -1 is below 0"),
    "scene without seed": (lambda root, fp: _scene_json(fp, _without(SCENE, "seed")),
                           "crgnav_scene.json: field 'seed' is missing"),
    "scene seed x": (lambda root, fp: _scene_json(fp, {**SCENE, "seed": "x"}),
                     "crgnav_scene.json: field 'seed' must be a whole number >= 0, got 'x'"),
    "scene a list": (lambda root, fp: _scene_json(fp, [SCENE]), "crgnav_scene.json: not a crgnav scene description"),
    "scene spec 5": (lambda root, fp: _scene_json(fp, {**SCENE, "spec": 5}), "crgnav_scene.json: field 'spec' must be"),
}


BAD = {"missing graph": "FloorPlan21: graph.json is missing", "graph not json": "FloorPlan21: graph.json is not valid JSON",
       "graph not node-link": "FloorPlan21: graph.json is not a networkx node-link graph",
       "off-grid rotation": "FloorPlan21: graph.json: state key '0.00|0.00|30|0' has rotation 30",
       "feature missing a state": f"FloorPlan21: resnet18_featuremap.hdf5 has no entry for state {B}",
       "detections wrong width": f"FloorPlan21: detr_features_22cls.hdf5 entry {A} has shape (100, 200)",
       "no detections": "FloorPlan21: no detection file", "no visibility": "FloorPlan21: no visibility map",
       "unknown scene": "'FloorPlan31' is not an AI2-THOR scene",
       **{case: needle for case, (_, needle) in IMPORT_VALUES.items()}}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_folder_is_one_error_line(case, tmp_path, capsys):
    root = write_fixture(tmp_path / "data")
    extra = _break(root, case)
    rc = main(["import-ai2thor", str(root), "--out", str(tmp_path / "o.h5"), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and err.startswith("toolkit import-ai2thor: error: ") and BAD[case] in err, err
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.h5.parts").exists()  # nothing written


@pytest.mark.parametrize("argv, needle", [
    (["--scenes", "5-3"], "bad scene range '5-3': it is empty"),
    (["--scenes", ","], "names no scene"),
    (["--seed", "-5"], "argument --seed: value must be at least 0, got -5"),
])
def test_bad_import_arguments_are_one_error_line(fixture_dir, tmp_path, capsys, argv, needle):
    """``--scenes 5-3`` printed "up to date: 0 scenes" and wrote nothing with exit 0;
    ``--seed -5`` was an internal error (exit 70)."""
    rc = main(["import-ai2thor", str(fixture_dir), "--out", str(tmp_path / "o.h5"), "--no-progress", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "o.h5").exists()


@pytest.mark.parametrize("make", ["no folder", "no scenes"])
def test_bad_data_dir_is_one_error_line(make, tmp_path, capsys):
    root = tmp_path / "data"
    if make == "no scenes":
        (root / "other").mkdir(parents=True)
    rc = main(["import-ai2thor", str(root), "--out", str(tmp_path / "o.h5")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and ("not found" in err or "holds no FloorPlan" in err)


def test_export_refuses_a_non_dataset(tmp_path, capsys):
    (tmp_path / "x.h5").write_text("not hdf5")
    assert main(["export-ai2thor", str(tmp_path / "x.h5"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_export_refuses_a_folder_of_other_data_and_replaces_an_earlier_export(synthetic_dataset, fixture_dir,
                                                                            tmp_path, capsys):
    assert main(["export-ai2thor", str(synthetic_dataset), "--out", str(fixture_dir), "--no-progress"]) == 2
    assert "holds no earlier export" in capsys.readouterr().err
    out = tmp_path / "o"
    (out / "FloorPlan30").mkdir(parents=True)
    (out / "crgnav.json").write_text(json.dumps({"scenes": {"FloorPlan30": "kitchen_test_09"}}))
    assert main(["export-ai2thor", str(synthetic_dataset), "--out", str(out), "--no-progress"]) == 0
    assert not (out / "FloorPlan30").exists() and (out / "FloorPlan1" / "graph.json").is_file()


def test_import_and_export_take_a_config_file_and_record_it(fixture_dir, small_datasets, tmp_path, capsys):
    def toml(**fields) -> Path:
        path = tmp_path / "options.toml"
        path.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items()))
        return path

    out = tmp_path / "fp21.h5"
    config = toml(data_dir=str(fixture_dir), out=str(out), scenes=["21"], seed=3, progress=False)
    assert main(["import-ai2thor", "--config", str(config), "--episodes-per-scene", "4"]) == 0  # a flag beside it
    with h5py.File(out, "r") as fh:
        recorded = json.loads(fh.attrs["build_config"])  # the import config the options resolve to
    assert (recorded["data_dir"], recorded["scenes"]) == (str(fixture_dir.resolve()), ["FloorPlan21"])
    assert (recorded["seed"], recorded["episodes_per_scene"], recorded["image_size"]) == (3, 4, 300)
    for fields, needle in (({"out": "x.h5"}, "data_dir is required"),
                           ({"data_dir": str(fixture_dir), "out": "y.h5", "image_size": 5}, "image_size must be at least 16"),
                           ({"data_dir": str(fixture_dir), "out": "y.h5", "backbone": "x"}, "backbone must be one of")):
        capsys.readouterr()
        assert main(["import-ai2thor", "--config", str(toml(**fields))]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, err
    one, _ = small_datasets
    thor = tmp_path / "thor"
    assert main(["export-ai2thor", "--config", str(toml(dataset=str(one), out=str(thor), progress=False))]) == 0
    assert json.loads((thor / "crgnav.json").read_text())["export_config"] == {
        "dataset": str(one), "out": str(thor), "progress": False}


def _files(root: Path) -> dict[str, bytes]:
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}


def _beside(out: Path) -> list[str]:
    """What lies next to an export folder (staging folders, a lock)."""
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith((f".{out.name}", f"{out.name}.")))


@pytest.fixture(scope="module")
def small_datasets(tmp_path_factory) -> tuple[Path, Path]:
    """Two small synthetic datasets: one scene (FloorPlan1 when exported), and two others."""
    from toolkit.testing import SCENES, write_synthetic_dataset

    root = tmp_path_factory.mktemp("small")
    return (write_synthetic_dataset(root / "one.h5", scenes=SCENES[:1]),
            write_synthetic_dataset(root / "two.h5", seed=7, scenes=SCENES[2:4]))


@pytest.mark.parametrize("make", ["missing", "not hdf5"])
def test_an_export_of_a_bad_input_creates_nothing(tmp_path, capsys, make):
    """The --out folder was created before the input was read."""
    source = tmp_path / "in.h5"
    if make == "not hdf5":
        source.write_text("x")
    out = tmp_path / "new" / "thor"
    assert main(["export-ai2thor", str(source), "--out", str(out)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not out.parent.exists()


def test_an_interrupted_or_failed_export_keeps_the_earlier_one(small_datasets, tmp_path, capsys, monkeypatch):
    """An export over an earlier one deleted its crgnav.json and episode pickles first: a
    Ctrl-C or a failure left neither export, and the rerun was refused ("holds no earlier export")."""
    import errno

    one, two = small_datasets
    out = tmp_path / "thor"
    assert main(["export-ai2thor", str(one), "--out", str(out), "--no-progress"]) == 0
    (out / "notes.txt").write_text("mine")  # not the export's: every export keeps it
    before = _files(out)
    real = F.dump_episodes

    def interrupted(path, episodes):
        raise KeyboardInterrupt

    def full(path, episodes):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    for fault, code, needle in ((interrupted, 130, "interrupted"), (full, 2, "No space left on device")):
        monkeypatch.setattr(F, "dump_episodes", fault)
        assert main(["export-ai2thor", str(two), "--out", str(out), "--no-progress"]) == code
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, err
        assert _files(out) == before and _beside(out) == []
    monkeypatch.setattr(F, "dump_episodes", real)
    assert main(["export-ai2thor", str(two), "--out", str(out), "--no-progress"]) == 0
    scenes = json.loads((out / "crgnav.json").read_text())["scenes"]
    assert sorted(scenes) == ["FloorPlan21", "FloorPlan221"]  # FloorPlan1, the earlier export's, is gone
    assert sorted(p.name for p in out.iterdir()) == sorted([*scenes, "crgnav.json", "notes.txt", "test_val_split"])
    assert (out / "notes.txt").read_text() == "mine" and _beside(out) == []


@pytest.mark.parametrize("killed", ["while writing", "between the renames", "after the renames",
                                    "while deleting the earlier one"])
def test_an_export_killed_anywhere_is_finished_by_the_next(small_datasets, tmp_path, killed):
    """What a SIGKILL leaves at each point of an export over an earlier one; the next export
    ends with one whole export and nothing beside it (no half-written folder, no earlier one)."""
    import shutil

    one, _ = small_datasets
    out = tmp_path / "thor"
    assert main(["export-ai2thor", str(one), "--out", str(out), "--no-progress"]) == 0
    (out / "notes.txt").write_text("mine")
    before = _files(out)
    staging, old = tmp_path / ".thor.export-new", tmp_path / ".thor.export-old"
    if killed == "while writing":
        (staging / "FloorPlan1").mkdir(parents=True)  # half a new export
    elif killed == "between the renames":
        shutil.copytree(out, staging)
        out.rename(old)
    elif killed == "after the renames":
        shutil.copytree(out, old)
        (out / "notes.txt").unlink()  # still in the earlier folder, not yet moved over
    else:
        shutil.copytree(out, old)  # notes.txt moved over; crgnav.json the first thing deleted
        (old / "notes.txt").unlink()
        (old / "crgnav.json").unlink()
    assert main(["export-ai2thor", str(one), "--out", str(out), "--no-progress"]) == 0
    assert _files(out).keys() == before.keys() and (out / "notes.txt").read_text() == "mine"
    assert _beside(out) == []


def test_an_earlier_export_with_malformed_scenes_is_one_line(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "thor"
    out.mkdir()
    (out / "crgnav.json").write_text(json.dumps({"scenes": 5}))  # was an internal error (exit 70)
    assert main(["export-ai2thor", str(synthetic_dataset), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "crgnav.json: field 'scenes' must be an object" in err, err


# ---------------------------------------------------------------------- round trips
def assert_same_dataset(a, b, box_atol: float = 1e-6) -> None:
    """Export -> import keeps transitions, goals, distances, episodes and observations (boxes
    up to float32 rounding through 300 px pixels), and the observation contract."""
    from toolkit.models.checkpoint import observation_contract

    assert [(s.scene_id, s.room_type, s.split, s.num_states) for s in a.scenes] == \
        [(s.scene_id, s.room_type, s.split, s.num_states) for s in b.scenes]
    for name in ("states", "transitions", "goal", "distance", "present", "appearance", "features"):
        x, y = getattr(a, name), getattr(b, name)
        x, y = (v.dense() if hasattr(v, "dense") else v for v in (x, y))  # packed / on-disk rows
        np.testing.assert_array_equal(x, y, err_msg=name)
    np.testing.assert_allclose(a.nodes, b.nodes, atol=box_atol, rtol=0)
    assert a.episodes.keys() == b.episodes.keys()
    for split in a.episodes:
        np.testing.assert_array_equal(a.episodes[split], b.episodes[split])
    assert observation_contract(a) == observation_contract(b)


@pytest.fixture(scope="module")
def synthetic_export(synthetic_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("syn_thor") / "data"
    assert main(["export-ai2thor", str(synthetic_dataset), "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def synthetic_reimport(synthetic_export, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("syn_back") / "back.h5"
    assert main(["import-ai2thor", str(synthetic_export), "--out", str(out), "--no-progress",
                 "--episodes", str(synthetic_export / "test_val_split")]) == 0
    return out


def test_round_trip_synthetic(synthetic, synthetic_reimport):
    assert_same_dataset(synthetic, open_dataset(synthetic_reimport))
    assert inspect_file(synthetic_reimport)["valid"]


def test_import_continues_after_a_failed_scene(synthetic, synthetic_export, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(synthetic_export, data)
    graph = (data / "FloorPlan322" / "graph.json").read_text()
    (data / "FloorPlan322" / "graph.json").write_text("{")
    out = tmp_path / "back.h5"
    args = ["import-ai2thor", str(data), "--out", str(out), "--episodes", str(data / "test_val_split"), "--no-progress"]
    assert main(args) == 2  # scenes go in FloorPlan order: 1, 21, 201, 221 are finished parts
    assert "FloorPlan322: graph.json is not valid JSON" in capsys.readouterr().err
    assert len(list((tmp_path / "back.h5.parts").glob("*.h5"))) == 4
    (data / "FloorPlan322" / "graph.json").write_text(graph)
    assert main(args) == 0
    assert "6 scenes (2 imported now" in capsys.readouterr().out
    assert_same_dataset(synthetic, open_dataset(out))
    assert not (tmp_path / "back.h5.parts").exists()


@pytest.mark.parametrize("scene_id", ["../../evil", "ABSOLUTE", 5, "a/b", "", ".hidden"])
def test_a_scene_id_from_a_file_is_never_a_path(scene_id, synthetic_export, tmp_path, capsys):
    """crgnav_scene.json's scene_id names the part file: anything but the schema's id rule is
    refused before a file is written (a "../../evil" id wrote two folders up, an absolute
    one where it pointed, an integer one was re-imported on every rerun)."""
    import json
    import shutil

    data = tmp_path / "a" / "b" / "data"
    shutil.copytree(synthetic_export, data)
    if scene_id == "ABSOLUTE":
        scene_id = str(tmp_path / "victim")
    info_path = data / "FloorPlan21" / "crgnav_scene.json"
    info = json.loads(info_path.read_text())
    info["scene_id"] = scene_id
    info_path.write_text(json.dumps(info))
    out = tmp_path / "a" / "b" / "out" / "back.h5"
    before = sorted(p for p in tmp_path.rglob("*") if p.is_file())
    assert main(["import-ai2thor", str(data), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a scene id" in err and "FloorPlan21" in err, err
    assert sorted(p for p in tmp_path.rglob("*") if p.is_file()) == before  # nothing written anywhere
    assert not out.parent.exists()


def test_two_scene_folders_with_one_id_are_refused(synthetic_export, tmp_path, capsys):
    import json
    import shutil

    data = tmp_path / "data"
    shutil.copytree(synthetic_export, data)
    first = json.loads((data / "FloorPlan21" / "crgnav_scene.json").read_text())["scene_id"]
    info_path = data / "FloorPlan221" / "crgnav_scene.json"
    info = json.loads(info_path.read_text())
    info["scene_id"] = first
    info_path.write_text(json.dumps(info))
    assert main(["import-ai2thor", str(data), "--out", str(tmp_path / "x.h5"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"both hold scene {first!r}" in err and err.count("\n") == 1, err
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.parts").exists()


def test_reference_style_loader_reads_an_export(synthetic, synthetic_export):
    """A few lines of plain networkx / h5py / json / pickle, the way the reference agents read
    a scene: replay each val episode's optimal actions with the controller's neighbour test
    and end where the visibility map lists the target."""
    moves = {0: None, 1: -45, 2: 45, 3: -30, 4: 30}
    split = synthetic_export / "test_val_split"
    with open(split / "kitchen_val_22.pkl", "rb") as fh:
        episodes = pickle.load(fh)  # the reference code's own call, on a file this test just exported
    assert {type(e["glove_embedding"]) for e in episodes} == {np.ndarray}
    scene = episodes[0]["scene"]
    folder = synthetic_export / scene
    graph = nx.node_link_graph(json.loads((folder / "graph.json").read_text()), edges="links").to_directed()
    visible = json.loads((folder / "visible_object_map_1.5.json").read_text())
    optimal = json.loads((folder / "optimal_action.json").read_text())
    grid = json.loads((folder / "grid.json").read_text())
    assert {"x", "y", "z"} <= set(grid[0])
    with h5py.File(folder / "resnet18_featuremap.hdf5", "r") as feats, \
            h5py.File(folder / "detr_features_22cls.hdf5", "r") as det:
        assert set(feats.keys()) == set(graph.nodes) and feats[next(iter(graph.nodes))].shape == synthetic.feature_shape
        for ep in (e for e in episodes if e["scene"] == scene):
            state, target = ep["state"], ep["goal_object_type"]
            for _ in range(200):
                action = optimal[state][target]
                if action == DONE:
                    break
                x, z, rot, hor = (float(v) for v in state.split("|"))
                if moves[action] is None:
                    dx, dz = {0: (0, 1), 45: (1, 1), 90: (1, 0), 135: (1, -1), 180: (0, -1),
                              225: (-1, -1), 270: (-1, 0), 315: (-1, 1)}[int(rot)]
                    nxt = f"{x + 0.25 * dx:0.2f}|{z + 0.25 * dz:0.2f}|{int(rot)}|{int(hor)}"
                elif action in (1, 2):
                    nxt = f"{x:0.2f}|{z:0.2f}|{int(rot + moves[action]) % 360}|{int(hor)}"
                else:
                    nxt = f"{x:0.2f}|{z:0.2f}|{int(rot)}|{int(hor + moves[action])}"
                assert nxt in graph.neighbors(state)  # every optimal action succeeds
                state = nxt
            assert any(state in visible[oid] for oid in ep["task_data"])  # Done succeeds
            rows = det[state][()]
            target_rows = rows[rows[:, 257] == CATEGORY_INDEX[target] + 1]
            assert len(target_rows) == 1 and 0 < target_rows[0, 256] <= 1 and (target_rows[0, 260:] <= 300).all()


# ---------------------------------------------------------------------- learned candidates
CANDIDATES = ("boxes", "score", "label", "depth", "appearance")


def write_learned_copy(dst: Path) -> Path:
    """A one-cell synthetic scene recorded as learned perception, with ``candidates/*`` as a
    learned build stores them: each present category's node row, best score first, each
    beside a double. The first category's double has the node row's score, a larger box and
    the lower slot: a tie the build's region areas broke, which box area or slot order would
    break the other way; the others' doubles score half as much."""
    from toolkit.offline import schema
    from toolkit.testing import ONE_TURN_SCENES, write_perception_copy, write_synthetic_dataset

    src = write_synthetic_dataset(dst.with_name(f"{dst.stem}.src.h5"), scenes=ONE_TURN_SCENES[4:5])  # 16 states
    write_perception_copy(src, dst, "learned")
    ds = open_dataset(dst)
    k_max = schema.MAX_CANDIDATES
    with h5py.File(dst, "a") as fh:
        for scene in ds.scenes:
            n = scene.num_states
            cand = {"boxes": np.zeros((n, k_max, 4), np.float32), "score": np.zeros((n, k_max), np.float32),
                    "label": np.full((n, k_max), -1, np.int16), "depth": np.zeros((n, k_max), np.float32),
                    "appearance": np.zeros((n, k_max, ds.appearance_dim), np.float16)}
            for i in range(n):
                g = scene.offset + i
                node = ds.nodes[g]
                slots = []
                for j, c in enumerate(np.flatnonzero(ds.present[g])):
                    row = (node[c, :4], node[c, 4], c, node[c, 6], ds.appearance[g][c])
                    tie = j == 0
                    double = ((0, 0, 1, 1) if tie else node[c, :4] / 2, node[c, 4] * (1 if tie else 0.5), c,
                              node[c, 6] + 1, np.full(ds.appearance_dim, 0.5))
                    slots += [double, row]
                slots.sort(key=lambda r: -r[1])  # stable: a tied double stays in the lower slot
                assert len(slots) <= k_max
                for k, values in enumerate(slots):
                    for name, v in zip(CANDIDATES, values):
                        cand[name][i, k] = v
            group = fh[schema.SCENES_GROUP][scene.scene_id]
            for name, array in cand.items():
                schema.create_checked(group, f"candidates/{name}", array)
    return dst


def read_candidates(path: Path) -> dict[str, dict[str, np.ndarray]]:
    with h5py.File(path, "r") as fh:
        return {sid: {n: g[f"candidates/{n}"][()] for n in CANDIDATES} for sid, g in fh["scenes"].items()}


def assert_same_learned(original: Path, back: Path) -> None:
    """The round trip of a learned file: candidates (boxes to float32 rounding through 300 px)
    and node rows as the original's, the same perception record, a valid file."""
    assert_same_dataset(open_dataset(original), open_dataset(back))
    a, b = read_candidates(original), read_candidates(back)
    assert a.keys() == b.keys()
    for sid in a:
        for name in CANDIDATES:
            x, y = a[sid][name], b[sid][name]
            assert x.dtype == y.dtype, name
            if name == "boxes":
                np.testing.assert_allclose(x, y, atol=1e-6, rtol=0, err_msg=f"{sid}/{name}")
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"{sid}/{name}")
    with h5py.File(original, "r") as fa, h5py.File(back, "r") as fb:
        assert fa.attrs["perception"] == fb.attrs["perception"]
    info = inspect_file(back)
    assert info["valid"], info["problems"]


def test_learned_candidates_round_trip_with_the_builds_tie_breaks(tmp_path):
    from toolkit.offline.perception import choose_rows

    learned = write_learned_copy(tmp_path / "learned.h5")
    thor, back = tmp_path / "thor", tmp_path / "back.h5"
    assert main(["export-ai2thor", str(learned), "--out", str(thor), "--no-progress"]) == 0
    info = json.loads((thor / "crgnav.json").read_text())
    assert info["detr_rows"] == "candidates" and info["perception"]["mode"] == "learned"
    assert info["detr_columns"] == {"depth": F.DETR_DEPTH, "node_row": F.DETR_NODE_ROW}
    cand = next(iter(read_candidates(learned).values()))
    lab, score = cand["label"], cand["score"]
    s, k = np.argwhere((lab[:, :-1] >= 0) & (lab[:, :-1] == lab[:, 1:]) & (score[:, :-1] == score[:, 1:]))[0]
    folder = next(p for p in thor.iterdir() if p.name.startswith("FloorPlan"))
    with h5py.File(folder / F.DETR, "r") as fh:
        rows = fh[F.state_key(*open_dataset(learned).states[s].tolist())][()]
    n = int((lab[s] >= 0).sum())
    assert rows.shape == (F.DETR_ROWS, F.DETR_WIDTH) and not rows[n:].any()  # the layout's empty rows
    np.testing.assert_array_equal(rows[:n, F.DETR_LABEL], lab[s, :n] + 1)
    np.testing.assert_array_equal(rows[:n, F.DETR_SCORE], score[s, :n])
    # the tied double (slot k) would win by box area and by slot; the node-row column keeps the build's choice
    box = cand["boxes"][s, :n]
    by_box = choose_rows(lab[s, :n], score[s, :n], np.prod(box[:, 2:] - box[:, :2], -1), cand["depth"][s, :n])
    assert by_box[lab[s, k]] == k and rows[k, F.DETR_NODE_ROW] == 0 and rows[k + 1, F.DETR_NODE_ROW] == 1
    assert main(["import-ai2thor", str(thor), "--out", str(back), "--episodes", str(thor / "test_val_split"),
                 "--no-progress"]) == 0
    assert_same_learned(learned, back)


def _edit_candidates(path: Path, name: str, edit) -> None:
    with h5py.File(path, "a") as fh:
        g = fh["scenes"][next(iter(fh["scenes"]))]
        value = edit(g[name][()]) if edit else None
        del g[name]
        if value is not None:
            g.create_dataset(name, data=value)


@pytest.mark.parametrize("case, edit, needle", [
    ("a label of 30", ("candidates/label", lambda v: np.where(v >= 0, 30, v)), "candidates/label holds values outside"),
    ("a score of 2", ("candidates/score", lambda v: np.where(v > 0, 2, v)), "a candidate's score is outside (0, 1]"),
    ("no depth", ("candidates/depth", None), "holds candidates but no candidates/depth"),
    ("a short label", ("candidates/label", lambda v: v[:, :3]), "candidates/label is shape (16, 3)"),
    ("a node row no candidate", ("candidates/depth", lambda v: v + 7), "is none of the state's candidates"),
])
def test_an_export_of_bad_candidates_is_one_line(case, edit, needle, tmp_path, capsys):
    learned = write_learned_copy(tmp_path / "learned.h5")
    _edit_candidates(learned, *edit)
    out = tmp_path / "new" / "thor"
    assert main(["export-ai2thor", str(learned), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not out.parent.exists()  # found before anything is created


@pytest.mark.slow  # trains a detector and builds two rooms
def test_round_trip_of_a_learned_build(cheap_detector, tmp_path):
    from toolkit.offline.build import build_dataset
    from toolkit.testing import tiny_learned_recipe

    learned, thor, back = tmp_path / "learned.h5", tmp_path / "thor", tmp_path / "back.h5"
    build_dataset(tiny_learned_recipe(), learned, workers=1, progress=False)
    assert main(["export-ai2thor", str(learned), "--out", str(thor), "--no-progress"]) == 0
    assert main(["import-ai2thor", str(thor), "--out", str(back), "--episodes", str(thor / "test_val_split"),
                 "--no-progress"]) == 0
    assert_same_learned(learned, back)
    assert (read_candidates(back)["bathroom_val_00"]["label"] >= 0).sum(1).max() > 1  # several candidates a frame


def test_export_numbers_scenes_like_ai2thor(synthetic_export):
    names = sorted(p.name for p in synthetic_export.iterdir() if p.name.startswith("FloorPlan"))
    # kitchen train/val, living room train/val, bedroom test, bathroom test
    assert names == sorted(["FloorPlan1", "FloorPlan21", "FloorPlan201", "FloorPlan221", "FloorPlan322", "FloorPlan422"])
    assert {F.split_of(F.parse_scene_name(n)) for n in names} == {"train", "val", "test"}


def test_evaluate_runs_on_an_import_with_a_checkpoint_of_the_same_contract(synthetic, synthetic_reimport, fixture_dir,
                                                                         tmp_path, capsys):
    from toolkit.models import ModelConfig, build_model
    from toolkit.models.checkpoint import save_checkpoint

    torch.set_num_threads(1)
    ckpt = tmp_path / "pre.pt"
    save_checkpoint(ckpt, "pretrain", build_model(ModelConfig.for_dataset(synthetic, **SMALL), seed=0), synthetic)
    assert main(["evaluate", "--dataset", str(synthetic_reimport), "--split", "val", "--agent", str(ckpt),
                 "--episodes-limit", "6"]) == 0
    assert "SR" in capsys.readouterr().out
    other = tmp_path / "fp21.h5"  # a real-format import: another contract, refused in one line
    assert main(["import-ai2thor", str(fixture_dir), "--out", str(other), "--scenes", "21", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--dataset", str(other), "--split", "val", "--agent", str(ckpt)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not fit the observations" in err


@pytest.mark.slow  # builds two PyBullet rooms
def test_round_trip_of_an_oracle_build_and_evaluate(tmp_path, capsys):
    from toolkit.models import ModelConfig, build_model
    from toolkit.models.checkpoint import save_checkpoint
    from toolkit.offline.build import build_dataset
    from toolkit.testing import tiny_recipe

    built, thor, back = tmp_path / "built.h5", tmp_path / "thor", tmp_path / "back.h5"
    build_dataset(tiny_recipe(val_scenes=0, test_scenes=1, room_types=("bathroom",), image_size=32), built,
                  workers=1, progress=False)
    assert main(["export-ai2thor", str(built), "--out", str(thor), "--no-progress"]) == 0
    assert main(["import-ai2thor", str(thor), "--out", str(back), "--episodes", str(thor / "test_val_split"),
                 "--no-progress"]) == 0
    original = open_dataset(built)
    assert_same_dataset(original, open_dataset(back))
    info = inspect_file(back)
    assert info["valid"], info["problems"]
    # objectIds come from the rooms' spec; every goal state is listed under an instance of its type
    visible = json.loads((thor / "FloorPlan401" / "visible_object_map_1.5.json").read_text())
    assert visible and all(F.object_type(oid) in CATEGORY_INDEX for oid in visible)
    torch.set_num_threads(1)
    ckpt = tmp_path / "pre.pt"
    save_checkpoint(ckpt, "pretrain", build_model(ModelConfig.for_dataset(original, **SMALL), seed=0), original)
    capsys.readouterr()
    assert main(["evaluate", "--dataset", str(back), "--split", "test", "--agent", str(ckpt), "--episodes-limit", "8"]) == 0
