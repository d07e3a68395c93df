"""The cluster recipes of examples/cluster/ (docs/cluster.md): a 2-shard build, merged, equals a
one-machine build array by array. The scripts run as written, on this machine: the host loop
with a launcher that runs each host's command locally, the Slurm script with the variables
of its two array tasks."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
CLUSTER = REPO / "examples" / "cluster"
# 2 scenes (1 train, 1 val) of one room type at 32 px: a shard each
RECIPE = {"description": "two small rooms", "train_scenes": 1, "val_scenes": 1, "test_scenes": 0,
          "image_size": 32, "size_scale": 0.5, "episodes_per_scene": 4, "backbone": "random", "seed": 3,
          "room_types": ["bathroom"]}


def _env(**extra: str) -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **extra}


def _run(cmd: list[str], cwd: Path, **extra: str) -> None:
    done = subprocess.run(cmd, cwd=cwd, env=_env(**extra), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (done.stdout[-1500:], done.stderr[-1500:])


def contents(path: Path) -> tuple[dict, dict]:
    """(file attributes, every dataset and scene attribute by name)."""
    arrays: dict = {}
    with h5py.File(path, "r") as fh:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fh.attrs.items()}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                arrays[name] = obj[()]
            arrays[f"{name}@attrs"] = {k: str(v) for k, v in obj.attrs.items()}

        fh.visititems(visit)
    return attrs, arrays


def assert_same_file(a: Path, b: Path, features_atol: float = 0.0) -> None:
    """Equal files, but for the record a merge keeps of its own options (``merge_config``);
    with ``features_atol`` the backbone's arrays within it (and digests of the contents,
    should the file record any, are not compared)."""
    attrs_a, arrays_a = contents(a)
    attrs_b, arrays_b = contents(b)
    for attrs in (attrs_a, attrs_b):
        attrs.pop("merge_config", None)
    if features_atol:
        for d in (attrs_a, attrs_b, *(v for v in (*arrays_a.values(), *arrays_b.values()) if isinstance(v, dict))):
            for key in [k for k in d if "checksum" in k or "sha" in k]:
                del d[key]
    assert attrs_a == attrs_b
    assert arrays_a.keys() == arrays_b.keys() and any(k.endswith("/features") for k in arrays_a)
    for key, value in arrays_a.items():
        if isinstance(value, np.ndarray):
            if features_atol and key.endswith(("/features", "/appearance")):
                np.testing.assert_allclose(value.astype(np.float32), arrays_b[key].astype(np.float32),
                                           atol=features_atol, rtol=1e-2, err_msg=key)
            else:
                np.testing.assert_array_equal(value, arrays_b[key], err_msg=key)
        else:
            assert value == arrays_b[key], key


@pytest.fixture(scope="module")
def recipe_and_single(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("cluster")
    recipe = root / "two.json"
    recipe.write_text(json.dumps(RECIPE))
    single = root / "single.h5"
    _run(["toolkit", "build-dataset", "--preset", str(recipe), "--out", str(single), "--workers", "1",
          "--device", "cpu", "--no-progress"], root)
    return recipe, single


def test_host_loop_shards_merge_to_the_one_machine_build(recipe_and_single, tmp_path):
    recipe, single = recipe_and_single
    launcher = tmp_path / "local.sh"  # "ssh HOST CMD", here: run CMD on this machine
    launcher.write_text('#!/bin/bash\nexec bash -c "$2"\n')
    launcher.chmod(0o755)
    out = tmp_path / "merged.h5"
    _run(["bash", str(CLUSTER / "build_hosts.sh")], tmp_path, HOSTS="host-a host-b", OUT=str(out),
         RECIPE=str(recipe), DEVICE="cpu", WORKERS="1", LAUNCH=str(launcher))
    assert sorted(p.name for p in tmp_path.glob("merged.shard*.h5")) == ["merged.shard1-of-2.h5",
                                                                          "merged.shard2-of-2.h5"]
    assert_same_file(single, out)


@pytest.mark.slow
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="the backbone pass on CUDA needs a CUDA device"))])
def test_slurm_array_tasks_merge_to_the_one_machine_build(recipe_and_single, tmp_path, device):
    recipe, single = recipe_and_single
    out = tmp_path / "merged.h5"
    for task in ("1", "2"):  # what Slurm runs for --array=1-2
        _run(["bash", str(CLUSTER / "build_slurm.sbatch")], tmp_path, OUT=str(out), RECIPE=str(recipe),
             DEVICE=device, SLURM_ARRAY_TASK_ID=task, SLURM_ARRAY_TASK_COUNT="2", SLURM_CPUS_PER_TASK="1")
    _run(["toolkit", "merge", str(tmp_path / "merged.shard1-of-2.h5"), str(tmp_path / "merged.shard2-of-2.h5"),
          "--out", str(out)], tmp_path)
    # the GPU's backbone maps equal the CPU's up to float rounding (stored as float16)
    assert_same_file(single, out, features_atol=0.0 if device == "cpu" else 1e-2)
