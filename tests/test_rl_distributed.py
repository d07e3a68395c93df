"""A3C across torchrun ranks (rl/distributed.py): local SGD, tested with 2 gloo ranks on the CPU."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from rl.distributed import LocalSGD, rank_share
from toolkit.distributed import Context

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("total", [0, 1, 7, 1000])
def test_rank_shares_add_up(total):
    shares = [rank_share(total, Context(r, 3, r, torch.device("cpu"), "gloo")) for r in range(3)]
    assert sum(shares) == total and max(shares) - min(shares) <= 1
    assert rank_share(None, Context(1, 3, 1, torch.device("cpu"), "gloo")) is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _average_rank(rank: int, world: int, port: int, out: str) -> None:
    from toolkit import distributed

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    ctx = distributed.init("cpu")
    flat = torch.full((5,), float(rank + 1))  # rank 0: 1, rank 1: 2
    sync = LocalSGD(ctx, flat, every=3)
    log = {"due": [sync.due(2), sync.due(3)]}
    if rank == 0:  # finished its budget: averages until rank 1 is done too
        log["totals"] = sync.finish((10.0, 100.0))
    else:  # one more average of its own, then done
        log["first"] = sync.average(False, (4.0, 40.0))
        log["totals"] = sync.finish((5.0, 50.0))
    log.update(flat=flat.tolist(), rounds=sync.rounds, next=sync.next)
    Path(out, f"rank{rank}.json").write_text(json.dumps(log))
    distributed.shutdown(ctx)


@pytest.mark.slow
def test_local_sgd_averages_and_finishes_together(tmp_path):
    mp.spawn(_average_rank, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2))
    assert r0["due"] == r1["due"] == [False, True]
    assert r0["flat"] == r1["flat"] == [1.5] * 5  # the mean of 1 and 2, on both ranks
    assert r1["first"] == [False, [14.0, 140.0]]  # rank 0 was done, rank 1 not yet
    assert r0["totals"] == r1["totals"] == [15.0, 150.0]
    assert r0["rounds"] == r1["rounds"] == 2 and r0["next"] == 9


@pytest.mark.slow
def test_finetune_on_two_ranks_under_torchrun(synthetic_dataset, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "toolkit", "finetune", "--dataset", str(synthetic_dataset), "--out", str(out),
           "--workers", "1", "--envs-per-worker", "2", "--episodes", "12", "--num-steps", "8",
           "--eval-every", "1000", "--eval-episodes", "4", "--log-every", "2", "--sync-every", "1",
           "--seq-len", "2", "--layers", "1", "--heads", "2"]
    # TMPDIR: torchrun leaves its torchelastic_* folder behind; in the test's folder, not /tmp
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "TMPDIR": str(tmp_path)}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["world_size"] == 2 and results["sync_rounds"] >= 1
    assert results["all_ranks"]["episodes"] >= 12 > results["episodes"]  # each rank ran its share
    assert results["all_ranks"]["steps"] > results["steps"]
    rows0 = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    rows1 = [json.loads(line) for line in (out / "log.rank1.jsonl").read_text().splitlines()]
    assert {r["rank"] for r in rows0 if r["kind"] == "train"} == {0} and {r["rank"] for r in rows1} == {1}
    assert not any(r["kind"] == "val" for r in rows1)  # rank 0 alone validates and writes checkpoints
    assert (out / "last.pt").exists() and not list(out.glob("*rank1*.pt"))
