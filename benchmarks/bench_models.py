"""Forward and forward+backward samples/s of the navigation models on the CPU.

A sample is one window of L frames -> one output step (represent + policy + action head).
Run: python benchmarks/bench_models.py [--threads 2] [--repeats 7]
Each figure is the best of ``--repeats`` timed rounds (this VM's timings are noisy).
"""

from __future__ import annotations

import argparse
import time

import torch

from toolkit.models import ModelConfig, Observations, build_model


def synthetic(batch: int, frames: int, cfg: ModelConfig) -> Observations:
    g = torch.Generator().manual_seed(0)
    return Observations(
        features=torch.randn(batch, frames, cfg.feature_channels, *cfg.feature_hw, generator=g).relu(),
        nodes=torch.rand(batch, frames, 22, 7, generator=g),
        appearance=torch.randn(batch, frames, 22, cfg.appearance_dim, generator=g).relu(),
        present=torch.rand(batch, frames, 22, generator=g) < 0.3,
        valid=torch.ones(batch, frames, dtype=torch.bool),
        target=torch.randint(0, 22, (batch,), generator=g),
    )


def measure(cfg: ModelConfig, batch: int, steps: int, backward: bool, repeats: int) -> float:
    model = build_model(cfg, seed=0)
    obs = synthetic(batch, steps + cfg.seq_len - 1, cfg)
    prev = torch.randint(0, 7, (batch, steps))

    def once() -> None:
        with torch.set_grad_enabled(backward):
            rep = model.represent(obs)
            logits, value, _ = model.policy(rep, prev, obs.target)
            bc = model.action_head(rep, obs.target)
            if backward:
                model.zero_grad(set_to_none=True)
                (logits.logsumexp(-1).mean() + value.square().mean() + bc.logsumexp(-1).mean()).backward()

    for _ in range(2):
        once()
    inner = max(1, 64 // batch)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            once()
        best = min(best, (time.perf_counter() - t0) / inner)
    return batch * steps / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=1, help="output steps T per sequence")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = [
        ("CRG-TSR fp32", ModelConfig(precision="fp32")),
        ("CRG-TSR bf16", ModelConfig(precision="bf16")),
        ("CRG-TSR auto", ModelConfig()),
        ("Baseline fp32", ModelConfig(variant="baseline", precision="fp32")),
        ("Baseline auto", ModelConfig(variant="baseline")),
    ]
    print(f"threads={args.threads} T={args.steps} (samples/s, best of {args.repeats})")
    print(f"{'model':<16}{'fwd b1':>10}{'fwd b64':>10}{'f+b b1':>10}{'f+b b64':>10}")
    for name, cfg in rows:
        figs = [measure(cfg, b, args.steps, bw, args.repeats) for bw in (False, True) for b in (1, 64)]
        print(f"{name:<16}" + "".join(f"{f:>10.0f}" for f in figs))


if __name__ == "__main__":
    main()
