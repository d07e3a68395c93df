"""Per device: pretraining samples/s and the build's backbone (ResNet18) pass in states/s.

    python benchmarks/bench_devices.py [--threads 2] [--batch 64] [--image-size 128]

Every device torch sees: the CPU, and each CUDA device when there is one (without CUDA the
GPU rows say so and are skipped). Pretraining is a training step of ``toolkit pretrain``
(gather on the host, move the batch once, forward, optimal-set loss, backward, clip, fused
AdamW) on the synthetic dataset at the standard preset's map sizes (features 512 x 4 x 4); the
backbone pass is ``toolkit.offline.perception.Backbone`` on batches of ``CHUNK`` uint8
frames, as the build feeds it. Each figure is the best of ``--repeats`` rounds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from bench_pretrain import extractor_optimizer, optimizer_step  # benchmarks/ is the script's folder

from pretrain.losses import action_loss
from toolkit.constants import NUM_ACTIONS, NUM_CATEGORIES
from toolkit.models import ModelConfig, build_model
from toolkit.models.nav import window_heads


def devices() -> list[torch.device]:
    return [torch.device("cpu")] + [torch.device("cuda", i) for i in range(torch.cuda.device_count())]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_of(fn, rounds: int, repeats: int, device: torch.device) -> float:
    """Seconds of the fastest of ``repeats`` timed rounds of ``rounds`` calls (after a warm-up)."""
    fn(0)
    sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(rounds):
            fn(i)
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return best


def pretrain_rate(dataset, cfg: ModelConfig, device: torch.device, batch: int, steps: int, repeats: int) -> float:
    """Training samples/s of pretraining's step on ``device``."""
    model = build_model(cfg, seed=0).to(device)
    params, opt = extractor_optimizer(model)
    rng = np.random.default_rng(0)
    n = dataset.features.shape[0]
    windows = rng.integers(-1, n, size=(steps * batch, cfg.seq_len))
    targets = rng.integers(0, NUM_CATEGORIES, size=steps * batch)
    labels = torch.from_numpy(rng.integers(0, NUM_ACTIONS, size=steps * batch)).to(device)
    optimal = torch.nn.functional.one_hot(labels, NUM_ACTIONS).bool()

    def step(i: int) -> None:
        mb = slice(i * batch, (i + 1) * batch)
        logits = window_heads(model, dataset, windows[mb], targets[mb])[0]
        optimizer_step(opt, params, action_loss(logits, optimal[mb], labels[mb], "optimal-set"))

    return steps * batch / best_of(step, steps, repeats, device)


def backbone_rate(device: torch.device, image_size: int, rounds: int, repeats: int) -> float:
    """States/s of the build's backbone pass on ``device`` (frames of ``image_size`` px)."""
    from toolkit.offline.build import CHUNK
    from toolkit.offline.perception import Backbone

    backbone = Backbone("random", 0, str(device))
    frames = np.random.default_rng(0).integers(0, 256, (CHUNK, image_size, image_size, 3), dtype=np.uint8)
    return rounds * CHUNK / best_of(lambda i: backbone(frames), rounds, repeats, device)


def standard_dims_dataset():
    """The synthetic dataset (:mod:`toolkit.testing`) with the standard preset's map sizes."""
    import tempfile
    from pathlib import Path

    from toolkit.offline.dataset import open_dataset
    from toolkit.testing import write_synthetic_dataset

    path = write_synthetic_dataset(Path(tempfile.mkdtemp()) / "synthetic_standard_dims.h5",
                                   feature_shape=(512, 4, 4), appearance_dim=256)
    return open_dataset(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--batch", type=int, default=64, help="pretraining samples per step")
    parser.add_argument("--steps", type=int, default=10, help="optimizer steps per timed round")
    parser.add_argument("--image-size", type=int, default=128, help="backbone frames (standard: 128)")
    parser.add_argument("--backbone-rounds", type=int, default=2, help="batches of frames per timed round")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dataset = standard_dims_dataset()
    print(f"threads={args.threads} batch={args.batch} image={args.image_size} px; "
          f"CUDA devices: {torch.cuda.device_count() if torch.cuda.is_available() else 0}")
    if not torch.cuda.is_available():
        print("no CUDA device: the GPU rows are skipped")
    print(f"{'device':<28}{'CRG-TSR auto samples/s':>24}{'fp32 samples/s':>16}{'backbone states/s':>19}")
    for device in devices():
        name = "cpu" if device.type == "cpu" else f"{device} {torch.cuda.get_device_name(device)}"
        rates = [pretrain_rate(dataset, ModelConfig.for_dataset(dataset, **over), device, args.batch, args.steps,
                               args.repeats) for over in ({}, {"precision": "fp32"})]
        states = backbone_rate(device, args.image_size, args.backbone_rounds, args.repeats)
        print(f"{name:<28}{rates[0]:>24.0f}{rates[1]:>16.0f}{states:>19.0f}")


if __name__ == "__main__":
    main()
