"""Faults and bad input: no build loses a finished room, corrupt data is caught (checksums,
finiteness, index ranges), one writer per ``--out``, and every bad input is one error line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from toolkit.agents import load_agent
from toolkit.cli import main
from toolkit.errors import CrgnavError
from toolkit.locking import lock_path, output_lock
from toolkit.models import ModelConfig, build_model
from toolkit.models.checkpoint import load_checkpoint, save_checkpoint
from toolkit.offline import build as build_mod
from toolkit.offline import schema
from toolkit.offline.build import build_dataset
from toolkit.offline.dataset import open_dataset
from toolkit.offline.inspect import inspect_file
from toolkit.offline.presets import BuildConfig, load_preset

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(d_model=32, heads=2, layers=1, hidden=32, ffn_dim=32, bc_hidden=32, baseline_dim=32,
             precision="fp32", seq_len=2)


def one_error_line(capsys, command: str, needle: str = "") -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"toolkit {command}: error:") and "Traceback" not in err[0], err
    assert needle in err[0], err
    return err[0]


def copy_of(src: Path, dst: Path) -> Path:
    shutil.copyfile(src, dst)
    return dst


def first_scene(fh, split: str | None = None) -> h5py.Group:
    scenes = fh[schema.SCENES_GROUP]
    return next(scenes[k] for k in sorted(scenes) if split is None or scenes[k].attrs["split"] == split)


# ---------------------------------------------------------------------- build resume
class _StubBackbone:
    identity = {"arch": "synthetic", "weights": "random"}


def _synthetic_builder(source: Path):
    """A stand-in for build_scene: copies a synthetic scene of the same split into the part
    file (what the builder's resume logic sees is the same: one atomic part per scene)."""
    calls = {"n": 0, "fail_at": None}

    def fake(task, cfg, parts_dir, device="cpu"):
        calls["n"] += 1
        if calls["n"] == calls["fail_at"]:
            raise KeyboardInterrupt
        part = Path(parts_dir) / f"{task.scene_id}.h5"
        with h5py.File(source, "r") as src, h5py.File(part.with_suffix(".h5.tmp"), "w") as dst:
            g = first_scene(src, task.split)
            dst.require_group(schema.SCENES_GROUP)
            src.copy(g, dst[schema.SCENES_GROUP], name=task.scene_id)
        os.replace(part.with_suffix(".h5.tmp"), part)
        return {"scene_id": task.scene_id, "states": 1, "timing": dict.fromkeys(build_mod.TIMING_KEYS, 0.0)}

    return fake, calls


FOUR = BuildConfig(preset="four", train_scenes=1, val_scenes=1, test_scenes=0, image_size=32,
                   room_types=("kitchen", "bathroom"))


@pytest.fixture
def fake_builder(synthetic_dataset, monkeypatch):
    fake, calls = _synthetic_builder(synthetic_dataset)
    monkeypatch.setattr(build_mod, "build_scene", fake)
    monkeypatch.setattr(build_mod, "_backbone", lambda cfg, device="cpu": _StubBackbone())
    real = build_mod.file_attributes  # the synthetic scenes' image size and appearance width
    monkeypatch.setattr(build_mod, "file_attributes", lambda *a: {**real(*a), "image_size": 16, "appearance_dim": 4})
    return calls


def _scene_ids(path: Path) -> list[str]:
    with h5py.File(path, "r") as fh:
        return sorted(fh[schema.SCENES_GROUP])


def test_resume_after_an_interrupted_assembly_keeps_every_finished_part(fake_builder, tmp_path, monkeypatch):
    out = tmp_path / "four.h5"
    parts = out.with_name(out.name + ".parts")
    fake_builder["fail_at"] = 3  # Ctrl-C after two rooms
    with pytest.raises(KeyboardInterrupt):
        build_dataset(FOUR, out, progress=False)
    assert len(_scene_ids(out)) == 2
    fake_builder["fail_at"] = None
    real_assemble = build_mod.assemble

    def killed(out_path, attrs, sources):  # the final assembly dies, as under SIGKILL
        (out_path.parent / f".{out_path.name}.dead.h5.tmp").write_bytes(b"half a file")
        raise KeyboardInterrupt

    monkeypatch.setattr(build_mod, "assemble", killed)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(FOUR, out, progress=False)
    assert len(list(parts.glob("*.h5"))) == 4 and len(_scene_ids(out)) == 2
    monkeypatch.setattr(build_mod, "assemble", real_assemble)
    summary = build_dataset(FOUR, out, progress=False)
    assert summary["scenes"] == 4 and len(_scene_ids(out)) == 4  # no finished room lost
    assert inspect_file(out)["valid"]
    assert not parts.exists()  # removed only once OUT holds every scene
    assert not list(tmp_path.glob(".four.h5.*")), "the killed run's temporary file is cleaned"


def test_parts_stay_until_the_assembled_file_is_verified(fake_builder, tmp_path, monkeypatch):
    out = tmp_path / "four.h5"
    monkeypatch.setattr(build_mod, "_holds_all", lambda out, wanted: False)
    build_dataset(FOUR, out, progress=False)
    assert len(list(out.with_name("four.h5.parts").glob("*.h5"))) == 4


def test_failed_first_build_leaves_no_empty_parts_folder(tmp_path, capsys):
    out = tmp_path / "x.h5"
    assert main(["build-dataset", "--backbone", str(tmp_path / "nope.pt"), "--out", str(out)]) == 2
    one_error_line(capsys, "build-dataset")
    assert not out.with_name("x.h5.parts").exists() and not lock_path(out).exists()


def test_build_workers_are_capped(fake_builder, tmp_path, capsys, monkeypatch):
    assert main(["build-dataset", "--workers", "10000", "--out", str(tmp_path / "o.h5")]) == 2
    one_error_line(capsys, "build-dataset", "--workers")
    _, pool = build_mod._run([object()], FOUR, tmp_path, workers=8)  # one scene: no pool at all
    assert pool is None


# ---------------------------------------------------------------------- checksums and values
def test_every_numeric_dataset_has_a_checksum(synthetic_dataset):
    seen = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and not name.endswith("state_names"):
            seen.append(name)
            assert obj.fletcher32 and obj.compression == "gzip", name

    with h5py.File(synthetic_dataset, "r") as fh:
        fh.visititems(visit)
    assert any(n.endswith("episodes") for n in seen) and any(n.endswith("features") for n in seen)


def _flip_a_byte(path: Path, dataset: str) -> None:
    with h5py.File(path, "r") as fh:
        d = first_scene(fh)[dataset]
        info = d.id.get_chunk_info(0)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        byte = fh.read(1)
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(bytes([byte[0] ^ 0x10]))


def test_a_flipped_bit_in_features_is_caught(synthetic_dataset, tmp_path, capsys):
    bad = copy_of(synthetic_dataset, tmp_path / "flipped.h5")
    _flip_a_byte(bad, "features")
    info = inspect_file(bad)
    assert not info["valid"] and any("features is corrupt" in p for p in info["problems"])
    assert inspect_file(bad, quick=True)["valid"]  # --quick does not read the features
    with pytest.raises(CrgnavError, match="corrupt"):
        open_dataset(bad)
    assert main(["inspect", str(bad)]) == 1


@pytest.mark.parametrize(("dataset", "value", "needle"), [
    ("features", np.nan, "non-finite"),
    ("detections/appearance", np.inf, "non-finite"),
    ("detections/depth", np.nan, "non-finite"),
    ("detections/confidence", 3.0, "outside"),
])
def test_non_finite_or_out_of_range_observations_are_caught(synthetic_dataset, tmp_path, capsys,
                                                             dataset, value, needle):
    bad = copy_of(synthetic_dataset, tmp_path / "nan.h5")
    with h5py.File(bad, "a") as fh:
        d = first_scene(fh, "val")[dataset]
        d[0] = value
    info = inspect_file(bad)
    assert not info["valid"] and any(dataset in p and needle in p for p in info["problems"]), info["problems"]
    if dataset in ("features", "detections/appearance"):  # what every model reads
        code = main(["evaluate", "--dataset", str(bad), "--split", "val", "--agent", "random"])
        assert code == 2
        one_error_line(capsys, "evaluate", "non-finite")


def test_state_names_are_checked_against_states(synthetic_dataset, tmp_path):
    bad = copy_of(synthetic_dataset, tmp_path / "names.h5")
    with h5py.File(bad, "a") as fh:
        first_scene(fh)["state_names"][0] = "9.99|9.99|0|0"
    assert any("state_names" in p for p in inspect_file(bad)["problems"])


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda g: g["episodes"].__setitem__((0, 0), 10_000), "out of range"),
    (lambda g: g["episodes"].__setitem__((0, 1), 99), "out of range"),
    (lambda g: g["transitions"].__setitem__((0, 0), 10_000), "transitions"),
    (lambda g: g.attrs.__setitem__("split", "dev"), "unknown split"),
])
def test_loading_refuses_indices_out_of_range(synthetic_dataset, tmp_path, capsys, edit, needle):
    bad = copy_of(synthetic_dataset, tmp_path / "idx.h5")
    with h5py.File(bad, "a") as fh:
        edit(first_scene(fh, "val"))
    with pytest.raises(CrgnavError, match=needle):
        open_dataset(bad)
    assert main(["evaluate", "--dataset", str(bad), "--split", "val", "--agent", "expert"]) == 2
    one_error_line(capsys, "evaluate")


@pytest.mark.parametrize(("attr", "value"), [
    ("categories", None), ("schema_version", "one"), ("feature_shape", "[8, 2"),
    ("config_fingerprint", None), ("appearance_dim", "wide"),
])
def test_malformed_file_attributes_are_one_line(synthetic_dataset, tmp_path, capsys, attr, value):
    bad = copy_of(synthetic_dataset, tmp_path / "attrs.h5")
    with h5py.File(bad, "a") as fh:
        if value is None:
            del fh.attrs[attr]
        else:
            fh.attrs[attr] = value
    code = main(["inspect", str(bad)])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert code == 2 and len(captured.err.strip().splitlines()) == 1 or code == 1 and attr in captured.out
    assert main(["evaluate", "--dataset", str(bad), "--split", "val", "--agent", "random"]) == 2
    one_error_line(capsys, "evaluate", attr)


def test_merge_validates_its_inputs_first(synthetic_dataset, tmp_path, capsys):
    bad = copy_of(synthetic_dataset, tmp_path / "bad.h5")
    with h5py.File(bad, "a") as fh:
        first_scene(fh)["features"][0] = np.nan
    out = tmp_path / "merged.h5"
    assert main(["merge", str(bad), str(synthetic_dataset), "--out", str(out)]) == 2
    one_error_line(capsys, "merge", "not a valid dataset")
    assert not out.exists()
    folder = tmp_path / "folder"
    folder.mkdir()
    assert main(["merge", str(synthetic_dataset), "--out", str(folder)]) == 2
    one_error_line(capsys, "merge", "is a folder")


# ---------------------------------------------------------------------- recipes
@pytest.mark.parametrize(("recipe", "needle"), [
    ({"image_size": 64.5}, "image_size"),
    ({"train_scenes": "2"}, "train_scenes"),
    ({"keep_images": "yes"}, "keep_images"),
    ({"size_scale": "big"}, "size_scale"),
    ({"room_types": "kitchen"}, "room_types"),
    ({"miss_prob": 2.0}, "miss_prob"),
    ([1, 2, 3], "JSON object"),
])
def test_impossible_recipes_are_refused(tmp_path, capsys, recipe, needle):
    path = tmp_path / "r.json"
    path.write_text(json.dumps(recipe))
    with pytest.raises(CrgnavError, match=needle):
        load_preset(str(path))
    assert main(["build-dataset", "--preset", str(path), "--out", str(tmp_path / "o.h5")]) == 2
    one_error_line(capsys, "build-dataset", needle)


# ---------------------------------------------------------------------- locking
def test_a_second_writer_is_refused(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "merged.h5"
    with output_lock(out):
        assert main(["merge", str(synthetic_dataset), "--out", str(out)]) == 2
        line = one_error_line(capsys, "merge", "another crgnav process")
        assert f"pid {os.getpid()}" in line
        assert not out.exists()
    assert not lock_path(out).exists()
    assert main(["merge", str(synthetic_dataset), "--out", str(out)]) == 0


def test_a_second_run_into_one_folder_is_refused(synthetic_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    with output_lock(run):
        for command in ("pretrain", "finetune"):
            args = [command, "--dataset", str(synthetic_dataset), "--out", str(run), "--workers", "1"]
            if command == "pretrain":
                args = args[:-2] + ["--episodes", "2", "--val-episodes", "2", "--epochs", "1", "--dagger", "0"]
            assert main(args) == 2
            one_error_line(capsys, command, "another crgnav process")
    assert not run.exists()


def test_a_stale_lock_is_taken_over(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "merged.h5"
    lock_path(out).write_text("pid 4000000 on a-dead-host\n")  # its owner died: no flock held
    assert main(["merge", str(synthetic_dataset), "--out", str(out)]) == 0
    assert "stale lock" in capsys.readouterr().err
    assert out.exists() and not lock_path(out).exists()


def test_the_lock_is_held_across_processes(synthetic_dataset, tmp_path):
    out = tmp_path / "merged.h5"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from toolkit.locking import output_lock\n"
         f"with output_lock({str(out)!r}):\n    print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(CrgnavError, match=f"pid {holder.pid}"), output_lock(out):
            pass
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    with output_lock(out):
        pass


# ---------------------------------------------------------------------- checkpoints
@pytest.fixture
def ckpt_path(synthetic, tmp_path) -> Path:
    model = build_model(ModelConfig.for_dataset(synthetic, **SMALL), seed=0)
    path = tmp_path / "bc.pt"
    save_checkpoint(path, "pretrain", model, synthetic)
    return path


def _edit_checkpoint(path: Path, fn) -> Path:
    ckpt = torch.load(path, weights_only=True)
    fn(ckpt)
    torch.save(ckpt, path)
    return path


def _first_float(state: dict) -> str:
    return next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda c: c["model_state"][_first_float(c["model_state"])].view(-1).__setitem__(0, float("nan")),
     "non-finite weights"),
    (lambda c: c["model_state"].__setitem__(_first_float(c["model_state"]),
                                            torch.zeros(3, 3)), "do not fit"),
    (lambda c: c.__setitem__("model_config", json.dumps(c["model_config"])), "model_config is a str"),
    (lambda c: c.pop("model_config"), "no model_config"),
])
def test_bad_checkpoints_are_refused(synthetic, synthetic_dataset, ckpt_path, capsys, edit, needle):
    _edit_checkpoint(ckpt_path, edit)
    with pytest.raises(CrgnavError, match=needle):
        load_agent(str(ckpt_path), synthetic)
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--agent", str(ckpt_path)]) == 2
    one_error_line(capsys, "evaluate", str(ckpt_path))
    if needle in ("non-finite weights", "model_config is a str"):
        with pytest.raises(CrgnavError, match=needle):
            load_checkpoint(ckpt_path)


class _Code:  # a pickled object of a class: what weights_only refuses
    pass


def test_checkpoint_messages(synthetic, tmp_path):
    with pytest.raises(CrgnavError, match="checkpoint not found"):
        load_agent(str(tmp_path / "runs" / "best.pt"), synthetic)
    with pytest.raises(CrgnavError, match="unknown agent"):
        load_agent("nonsense", synthetic)
    unsafe = tmp_path / "code.pt"
    torch.save({"kind": "pretrain", "x": _Code()}, unsafe)
    with pytest.raises(CrgnavError) as err:
        load_agent(str(unsafe), synthetic)
    text = str(err.value)
    assert "saved with code" in text and "weights_only" not in text and "unsafe" not in text.lower()


# ---------------------------------------------------------------------- CLI lines
@pytest.mark.parametrize(("argv", "command", "needle"), [
    (["evaluate", "--split", "val", "--agent", "random", "--seed", "-1"], "evaluate", "--seed"),
    (["evaluate", "--split", "val", "--agent", "random", "--episodes-limit", "0"], "evaluate", "--episodes-limit"),
    (["pretrain", "--heads", "0"], "pretrain", "heads"),
    (["pretrain", "--threads", "-1"], "pretrain", "--threads"),
    (["pretrain", "--threads", "100000"], "pretrain", "--threads"),
    (["finetune", "--workers", "10000"], "finetune", "--workers"),
    (["finetune", "--seed", "-3"], "finetune", "--seed"),
])
def test_bad_arguments_are_one_line(synthetic_dataset, tmp_path, capsys, argv, command, needle):
    out = tmp_path / "run"
    extra = ["--out", str(out)] if command != "evaluate" else []
    assert main([*argv, "--dataset", str(synthetic_dataset), *extra]) == 2
    one_error_line(capsys, command, needle)
    assert not out.exists()  # nothing created by a refused run


def test_output_paths_are_checked_before_the_work(synthetic_dataset, tmp_path, capsys, monkeypatch):
    import toolkit.evaluate as evaluate_mod

    monkeypatch.setattr(evaluate_mod, "evaluate_agent", lambda *a, **k: pytest.fail("evaluated first"))
    folder = tmp_path / "folder"
    folder.mkdir()
    assert main(["evaluate", "--dataset", str(synthetic_dataset), "--agent", "random", "--json", str(folder)]) == 2
    one_error_line(capsys, "evaluate", "is a folder")


def test_unexpected_errors_are_one_line_unless_debugging(synthetic_dataset, capsys, monkeypatch):
    import toolkit.offline.inspect as inspect_mod

    def broken(*a, **k):
        raise ValueError("a bug")

    monkeypatch.setattr(inspect_mod, "inspect_file", broken)
    assert main(["inspect", str(synthetic_dataset)]) == 70
    line = one_error_line(capsys, "inspect", "a bug")
    assert "--debug" in line and "CRGNAV_DEBUG" in line
    with pytest.raises(ValueError):
        main(["--debug", "inspect", str(synthetic_dataset)])
    monkeypatch.setenv("CRGNAV_DEBUG", "1")
    with pytest.raises(ValueError):
        main(["inspect", str(synthetic_dataset)])
    monkeypatch.setattr(inspect_mod, "inspect_file", lambda *a, **k: (_ for _ in ()).throw(
        PermissionError(13, "Permission denied", "/data/x.h5")))
    monkeypatch.delenv("CRGNAV_DEBUG")
    assert main(["inspect", str(synthetic_dataset)]) == 2
    one_error_line(capsys, "inspect", "/data/x.h5: Permission denied")


def test_help_documents_debug(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "--debug" in out and "CRGNAV_DEBUG" in out


def test_broken_pipe_is_quiet(tmp_path):
    script = ("import sys, toolkit.offline.inspect as m\n"
              "m.run = lambda args: [print('row', i) for i in range(200_000)] and 0\n"
              "from toolkit.cli import main\nsys.exit(main(['inspect', 'x.h5']))\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(f"{sys.executable} -c \"$SCRIPT\" | head -1", shell=True, capture_output=True,
                          text=True, env={**env, "SCRIPT": script}, timeout=120)
    assert proc.stdout == "row 0\n"
    assert proc.stderr == "", proc.stderr


def test_pretrain_resume_refuses_a_non_finite_last_checkpoint(synthetic_dataset, tmp_path):
    from dataclasses import replace

    from pretrain.train import PretrainConfig, pretrain

    cfg = PretrainConfig(dataset=str(synthetic_dataset), out=str(tmp_path / "r"), seq_len=2, layers=1, heads=2,
                         episodes=12, val_episodes=6, epochs=1, batch_size=16, dagger=0, precision="fp32",
                         val_sr=False)
    pretrain(cfg, progress=False)
    _edit_checkpoint(tmp_path / "r" / "last.pt",
                     lambda c: c["model_state"][_first_float(c["model_state"])].view(-1).__setitem__(0, float("nan")))
    with pytest.raises(CrgnavError, match="non-finite weights"):
        pretrain(replace(cfg, resume=True, epochs=2), progress=False)
