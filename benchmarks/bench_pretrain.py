"""Pretraining throughput: training samples/s, batch assembly included.

One sample = one window of L frames -> one action label. A timed step is what
``pretrain.train`` does per batch: fancy-index the windows, ``gather`` the observations from
the in-memory arrays, forward (represent + action head), cross-entropy, backward, clip, fused AdamW.

    python benchmarks/bench_pretrain.py --dataset /tmp/smoke.h5 [--threads 2]
    python benchmarks/bench_pretrain.py            # synthetic dataset of the smoke dims

Without ``--dataset`` it writes the synthetic dataset (:mod:`toolkit.testing`) with the smoke
preset's dimensions (features 512 x 3 x 3, appearance 256) to a temporary folder. Each figure is the best of ``--repeats`` rounds.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pretrain.losses import make_optimizer, trained_parameters
from toolkit.constants import NUM_ACTIONS, NUM_CATEGORIES
from toolkit.models import ModelConfig, build_model
from toolkit.models.nav import window_heads


def extractor_optimizer(model) -> tuple[list, torch.optim.Optimizer]:
    """Pretraining's parameters (all but the policy, which the stage does not train) and optimizer."""
    params = trained_parameters(model)
    return params, make_optimizer(params, lr=1e-3, weight_decay=0.0)


def optimizer_step(opt, params, loss) -> None:
    """One pretraining update: backward, gradient-norm clip, step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0, foreach=True)
    opt.step()


def measure(dataset, cfg: ModelConfig, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """(train samples/s, share of the time spent gathering)."""
    from toolkit.models.inputs import gather

    model = build_model(cfg, seed=0)
    params, opt = extractor_optimizer(model)
    rng = np.random.default_rng(0)
    n = dataset.features.shape[0]
    windows = rng.integers(-1, n, size=(steps * batch, cfg.seq_len))
    targets = rng.integers(0, NUM_CATEGORIES, size=steps * batch)
    labels = torch.from_numpy(rng.integers(0, NUM_ACTIONS, size=steps * batch))

    def step(i: int) -> None:
        mb = slice(i * batch, (i + 1) * batch)
        optimizer_step(opt, params, F.cross_entropy(window_heads(model, dataset, windows[mb], targets[mb])[0], labels[mb]))

    step(0)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(steps):
            step(i)
        best = min(best, time.perf_counter() - t0)
    t0 = time.perf_counter()
    for i in range(steps):
        gather(dataset, windows[i * batch : (i + 1) * batch], targets[i * batch : (i + 1) * batch])
    gather_time = time.perf_counter() - t0
    return steps * batch / best, gather_time / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=None, help="a dataset file (default: synthetic, smoke dims)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10, help="optimizer steps per timed round")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.dataset:
        from toolkit.offline.dataset import open_dataset

        dataset, source = open_dataset(args.dataset, splits=("train",)), args.dataset
    else:
        from toolkit.offline.dataset import open_dataset
        from toolkit.testing import write_synthetic_dataset

        path = write_synthetic_dataset(Path(tempfile.mkdtemp()) / "synthetic_smoke_dims.h5",
                                       feature_shape=(512, 3, 3), appearance_dim=256)
        dataset, source = open_dataset(path), "synthetic (smoke dims)"
    rows = [("CRG-TSR auto", {}), ("CRG-TSR fp32", {"precision": "fp32"}), ("Baseline auto", {"variant": "baseline"})]
    print(f"{source}: threads={args.threads} batch={args.batch} features={tuple(dataset.feature_shape)}")
    print(f"{'model':<16}{'train samples/s':>16}{'gather share':>14}")
    for name, overrides in rows:
        cfg = ModelConfig.for_dataset(dataset, **overrides)
        sps, share = measure(dataset, cfg, args.batch, args.steps, args.repeats)
        print(f"{name:<16}{sps:>16.0f}{share:>13.0%}")


if __name__ == "__main__":
    main()
