"""DDP scaling of pretraining on the CPU: samples/s with 1 and 2 gloo ranks at the same global batch.

    python benchmarks/bench_distributed.py [--cores 2] [--batch 64] [--steps 10]

The ranks are started as torchrun starts them (its environment variables, one process each)
and run pretraining's step under DistributedDataParallel (``pretrain.losses.ddp_loss``): each
rank gathers and trains on every N-th sample of the global batch, the gradients are
all-reduced. ``--cores`` are shared out: 1 rank gets all of them as torch threads, 2 ranks
half each (and 1 rank on half of them is timed too: what one rank does on its share), so the
figure is what torchrun buys on one machine of that many cores (on more
machines each rank has its own cores and the all-reduce goes over the network). The
synthetic dataset at the standard preset's map sizes; the best of ``--repeats`` rounds.
"""

from __future__ import annotations

import argparse
import os
import socket
import time

import numpy as np
import torch
import torch.multiprocessing as mp


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, args: argparse.Namespace, threads: int, queue) -> None:
    from bench_devices import standard_dims_dataset
    from bench_pretrain import extractor_optimizer, optimizer_step

    from pretrain.config import PretrainConfig
    from pretrain.losses import ddp_loss, sample_loss
    from pretrain.trajectories import Samples
    from toolkit import distributed
    from toolkit.constants import NUM_ACTIONS, NUM_CATEGORIES
    from toolkit.models import ModelConfig, build_model
    from toolkit.offline.dataset import open_dataset

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(threads)
    ctx = distributed.init("cpu")
    path = str(standard_dims_dataset().path) if rank == 0 else None  # written once, read by every rank
    dataset = open_dataset(distributed.broadcast(ctx, path))
    n = dataset.features.shape[0]
    cfg = PretrainConfig(seq_len=4, batch_size=args.batch, loss="expert", goal_weight=0.0)
    model = build_model(ModelConfig.for_dataset(dataset), seed=0)
    params, opt = extractor_optimizer(model)
    module = ddp_loss(model, cfg.loss, cfg.goal_weight, ctx) if ctx.distributed else None
    rng = np.random.default_rng(0)
    total = args.steps * args.batch
    samples = Samples(windows=rng.integers(-1, n, size=(total, 4)), targets=rng.integers(0, NUM_CATEGORIES, total),
                      labels=rng.integers(0, NUM_ACTIONS, total), episode=np.arange(total))

    def step(i: int) -> None:
        mb = np.arange(i * args.batch, (i + 1) * args.batch)[ctx.shard(args.batch)]
        optimizer_step(opt, params, sample_loss(model, dataset, samples, mb, cfg.loss, cfg.goal_weight, module)[0])

    step(0)
    best = float("inf")
    for _ in range(args.repeats):
        distributed.barrier(ctx)
        t0 = time.perf_counter()
        for i in range(args.steps):
            step(i)
        distributed.barrier(ctx)
        best = min(best, time.perf_counter() - t0)
    if ctx.is_main:
        queue.put(total / best)
    distributed.shutdown(ctx)


def rate(world: int, threads: int, args: argparse.Namespace) -> float:
    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    mp.spawn(_rank, args=(world, _free_port(), args, threads, queue), nprocs=world, join=True)
    return queue.get()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cores", type=int, default=os.cpu_count() or 2, help="CPU cores shared out among the ranks")
    parser.add_argument("--batch", type=int, default=64, help="global batch (samples per optimizer step)")
    parser.add_argument("--steps", type=int, default=10, help="optimizer steps per timed round")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    half = max(1, args.cores // 2)
    rows = [(1, max(1, args.cores)), (1, half), (2, half)]  # the middle row: one rank's cores alone
    rates = [rate(world, threads, args) for world, threads in rows]
    print(f"CRG-TSR pretraining (auto precision), global batch {args.batch}, {args.cores} cores")
    print(f"{'ranks':<8}{'threads/rank':>14}{'samples/s':>12}")
    for (world, threads), r in zip(rows, rates, strict=True):
        print(f"{world:<8}{threads:>14}{r:>12.0f}")
    print(f"scaling 1 -> 2 ranks: {rates[2] / rates[0]:.2f}x over 1 rank on all cores, "
          f"{rates[2] / rates[1]:.2f}x over 1 rank on half of them")


if __name__ == "__main__":
    main()
