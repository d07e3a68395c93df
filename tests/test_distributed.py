"""Pretraining under torchrun: 2 gloo ranks on the CPU equal one process at the same global batch.

The ranks are started the way torchrun starts them (its environment variables, one process
each, spawned); ``test_torchrun_cli`` runs the real ``torchrun -m toolkit pretrain``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from pretrain.train import PretrainConfig, pretrain
from toolkit.cli import main
from toolkit.io import load_torch
from toolkit.testing import small_pretrain_config

REPO = Path(__file__).resolve().parents[1]
# Float summation order is the only difference (a batch's loss summed over 2 shards, the
# gradients averaged by the all-reduce): ~1e-7 relative per step, which Adam's normalised
# updates can turn into up to lr (3e-4) on a weight whose gradient is near zero.
ATOL, RTOL = 2e-4, 1e-3


def tiny(dataset, out, **kw) -> PretrainConfig:
    """Expert round + one DAgger round (its samples are broadcast from rank 0), fp32."""
    return small_pretrain_config(dataset, out, **{"threads": 1, "dagger": 1, "dagger_episodes": 8,
                                                  "device": "cpu", **kw})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, cfg: dict, stop_after: int | None, counts: str) -> None:
    """One rank, with the variables torchrun sets; counts the samples its losses saw."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    import pretrain.losses as losses
    import pretrain.train as train

    seen = []
    original = losses.sample_loss

    def counting(model, dataset, samples, mb, *args, **kwargs):
        seen.append(len(mb))
        return original(model, dataset, samples, mb, *args, **kwargs)

    losses.sample_loss = counting
    train.pretrain(PretrainConfig(**cfg), progress=False, stop_after=stop_after)
    Path(counts, f"rank{rank}.json").write_text(json.dumps(sum(seen)))


def spawn_ranks(cfg: PretrainConfig, world: int, tmp: Path, stop_after: int | None = None) -> list[int]:
    """Run ``cfg`` on ``world`` ranks; the samples each rank's losses saw."""
    counts = tmp / f"counts-{len(list(tmp.glob('counts-*')))}"
    counts.mkdir()
    mp.spawn(_rank, args=(world, _free_port(), asdict(cfg), stop_after, str(counts)), nprocs=world, join=True)
    return [json.loads((counts / f"rank{r}.json").read_text()) for r in range(world)]


def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=ATOL, rtol=RTOL, msg=k)


@pytest.mark.slow
def test_two_gloo_ranks_equal_one_process_and_resume(synthetic_dataset, tmp_path):
    one = tiny(synthetic_dataset, tmp_path / "one")
    single = pretrain(one, progress=False)
    # two ranks, interrupted after the expert round, then resumed by both from last.pt
    two = replace(one, out=str(tmp_path / "two"))
    seen = spawn_ranks(two, 2, tmp_path, stop_after=1)
    assert load_torch(tmp_path / "two" / "last.pt")["epoch"] == 1
    seen_after = spawn_ranks(replace(two, resume=True), 2, tmp_path)
    expert = single["expert_samples"]
    # each sample seen by one rank: every 2nd of each batch of 16; the last batch holds one
    # sample (49 = 3 x 16 + 1), so rank 1 joins that step with a weight-0 stand-in sample
    assert expert % 16 == 1 and seen == [8 * 3 + 1, 8 * 3 + 1]
    assert sum(seen_after) == single["final"]["train_samples"]  # the DAgger round, shared between the ranks

    whole, split = load_torch(tmp_path / "one" / "last.pt"), load_torch(tmp_path / "two" / "last.pt")
    assert_same_weights(whole["model_state"], split["model_state"])
    for k in whole["dagger_samples"]:  # the same on-policy samples
        torch.testing.assert_close(whole["dagger_samples"][k], split["dagger_samples"][k], rtol=0, atol=0)
    results = json.loads((tmp_path / "two" / "results.json").read_text())
    assert results["world_size"] == 2 and single["world_size"] == 1
    assert results["final"]["train_loss"] == pytest.approx(single["final"]["train_loss"], rel=1e-4)
    log = [json.loads(line) for line in (tmp_path / "two" / "log.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["rank"], r["world_size"]) for r in log] == [(1, 0, 2), (2, 0, 2)]
    assert "rank" not in single["history"][0]


@pytest.mark.slow
def test_torchrun_cli(synthetic_dataset, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "toolkit", "pretrain", "--dataset", str(synthetic_dataset), "--out", str(out),
           "--seq-len", "2", "--layers", "1", "--heads", "2", "--episodes", "8", "--val-episodes", "4",
           "--epochs", "1", "--dagger", "0", "--batch-size", "8", "--no-val-sr", "--device", "cpu",
           "--no-progress"]
    # TMPDIR: torchrun leaves its torchelastic_* folder behind; in the test's folder, not /tmp
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "TMPDIR": str(tmp_path)}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "[rank 0/2] epoch   1" in done.stdout
    assert "[rank 1/2]" not in done.stdout  # rank 0 alone reports
    assert json.loads((out / "results.json").read_text())["world_size"] == 2
    assert (out / "last.pt").exists() and (out / "best.pt").exists()


@pytest.mark.parametrize(("env", "needle"), [
    ({"RANK": "abc", "WORLD_SIZE": "2"}, "RANK='abc' is not an integer"),
    ({"RANK": "5", "WORLD_SIZE": "2"}, "need 0 <= RANK < WORLD_SIZE"),
    ({"RANK": "0", "WORLD_SIZE": "0"}, "need 0 <= RANK < WORLD_SIZE"),
    ({"RANK": "0", "WORLD_SIZE": "2", "MASTER_PORT": "29500"}, "MASTER_ADDR is not set"),
    ({"RANK": "0", "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "x"}, "MASTER_PORT='x'"),
])
def test_bad_torchrun_variables_are_one_line(synthetic_dataset, tmp_path, monkeypatch, capsys, env, needle):
    """Checked before anything waits: RANK=5 of WORLD_SIZE=2 hung for minutes, RANK=abc was
    an internal error."""
    for name in ("MASTER_ADDR", "MASTER_PORT", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    for command in ("pretrain", "finetune"):
        assert main([command, "--dataset", str(synthetic_dataset), "--out", str(tmp_path / command)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
        assert not (tmp_path / command).exists()


def test_a_rank_that_never_comes_is_named_after_the_rendezvous_timeout(synthetic_dataset, tmp_path, monkeypatch,
                                                                        capsys):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(_free_port()))
    monkeypatch.setenv("CRGNAV_RENDEZVOUS_TIMEOUT", "2")
    started = time.monotonic()
    assert main(["pretrain", "--dataset", str(synthetic_dataset), "--out", str(tmp_path / "run")]) == 2
    assert time.monotonic() - started < 60
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ranks 1 did not join within 2 s" in err[0], err
