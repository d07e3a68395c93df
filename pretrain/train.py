"""``toolkit pretrain``: cross-entropy pretraining of the representation extractor + action head.

    toolkit pretrain --dataset smoke.h5 --model crg-tsr --out runs/pretrain

The paper's Section 3.6: windows of the last L observations along expert (Dijkstra)
trajectories, labelled with the optimal action, train ``model.represent`` and a small MLP
(``model.action_head``) with cross-entropy. Trajectories come from the train scenes, the
validation samples from the val scenes (always expert trajectories, so accuracies are
comparable between ``--trajectories expert`` and ``random``); see ``pretrain/trajectories.py``.

Loop: per epoch, shuffle (order = f(seed, epoch)), batches gathered from the in-memory arrays
(``toolkit.models.inputs.gather``), Adam, per-step learning rate = linear warm-up (first 3%
of the steps) then cosine decay to 5% of ``--lr``; gradients clipped to norm 1. After each
epoch: a line on stdout and in ``OUT/log.jsonl`` (epoch, train_loss, val_loss,
val_accuracy, lr, seconds), TensorBoard scalars in ``OUT/tb`` when tensorboard is
installed, ``OUT/last.pt`` and (when validation accuracy improved) ``OUT/best.pt``, both
atomic, both loadable with ``weights_only=True``. At the end ``OUT/results.json``.

``--resume`` continues from ``OUT/last.pt`` exactly: the samples are regenerated from the
seed (their digest is checked), and model, Adam, scheduler and torch RNG states are restored,
so the final weights equal an uninterrupted run's (same ``--threads``). It refuses a
checkpoint of another model config, dataset fingerprint or training config.

Default learning rate. The paper starts at 1e-5, far too slow for our budgets. Measured on
the smoke preset (crg-tsr default size, 300 train episodes = 1749 samples, 1067 val samples,
batch 64, 4-epoch cosine schedule, seed 0, 2 heavily shared cores), val accuracy per epoch:
lr 1e-3 -> 0.441, 0.481, 0.476, 0.358 (val loss rising after epoch 3: overfits the 4 train
rooms); lr 3e-4 -> 0.517, 0.501 (epochs 1-2; the run was cut short by CPU contention).
Majority class (MoveAhead) is 0.388, chance 1/6. Default: 3e-4 (better from the first epoch,
less overfitting). 1e-4 and 1e-5 were not measured in time.
With 2000 trajectories (11,425 samples; the default), 4 epochs at 3e-4 reach val accuracy
0.52 (epoch 3) in about 2 minutes on 2 idle cores, and the behaviour-cloning agent scores
20% SR on smoke val (random: 8%), 25% on test (random: 5.7%).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.cliconfig import add_dataclass_arguments, dataclass_from_args
from toolkit.errors import CrgnavError
from toolkit.models.config import GRAPHS, PRECISIONS, VARIANTS

TRAJECTORY_KINDS = ("expert", "random")  # pretrain.trajectories.TRAJECTORY_KINDS, without numpy-heavy import
WARMUP_FRACTION = 0.03
FINAL_LR_FRACTION = 0.05


@dataclass(frozen=True)
class PretrainConfig:
    """Options of ``toolkit pretrain`` (field docstrings are the ``--help`` texts)."""

    dataset: str = ""
    """dataset file (HDF5) with train and val scenes"""
    out: str = "runs/pretrain"
    """output folder: log.jsonl, last.pt, best.pt, results.json"""
    model: str = field(default="crg-tsr", metadata={"choices": VARIANTS})
    """model variant"""
    crg: bool = True
    """learned category relation graph (--no-crg: identity adjacency)"""
    temporal: bool = True
    """temporal attention (--no-temporal: ablate)"""
    spatial: bool = True
    """spatial attention (--no-spatial: ablate)"""
    region: bool = True
    """region attention (--no-region: ablate)"""
    graph: str = field(default="crg", metadata={"choices": GRAPHS})
    """adjacency construction (Table 6)"""
    seq_len: int = 4
    """L, frames per window"""
    heads: int = 4
    """attention heads"""
    layers: int = 2
    """layers of each attention module"""
    precision: str = field(default="auto", metadata={"choices": PRECISIONS})
    """matmul precision (auto: bf16 on CPUs with AMX)"""
    trajectories: str = field(default="expert", metadata={"choices": TRAJECTORY_KINDS})
    """training trajectories: expert paths, or random walks labelled by the expert"""
    episodes: int = 2000
    """training trajectories (episodes) drawn from the train scenes"""
    val_episodes: int = 200
    """validation trajectories (expert) drawn from the val scenes"""
    epochs: int = 4
    """passes over the training samples"""
    batch_size: int = 64
    """samples per optimizer step"""
    lr: float = 3e-4
    """peak Adam learning rate (warm-up, then cosine decay to 5%)"""
    weight_decay: float = 0.0
    """decoupled weight decay (AdamW); 0 is plain Adam"""
    grad_clip: float = 1.0
    """clip the gradient norm to this (0: off)"""
    seed: int = 0
    """seed of trajectories, shuffling and initial weights"""
    resume: bool = False
    """continue the run in --out from last.pt"""
    force: bool = False
    """start afresh even if --out holds a run (overwrites it)"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""

    # fields that do not change the result: a resumed run may differ in them
    RUNTIME_FIELDS = ("dataset", "out", "resume", "force", "threads")

    def validate(self) -> PretrainConfig:
        for name in ("episodes", "val_episodes", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise CrgnavError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise CrgnavError(f"--lr must be positive, got {self.lr}")
        if self.grad_clip < 0:
            raise CrgnavError(f"--grad-clip must be >= 0, got {self.grad_clip}")
        if self.resume and self.force:
            raise CrgnavError("--resume and --force contradict each other")
        return self

    def model_overrides(self) -> dict[str, Any]:
        """The ModelConfig fields these options set (data dimensions come from the dataset)."""
        return {"variant": self.model, "crg": self.crg, "temporal": self.temporal, "spatial": self.spatial,
                "region": self.region, "graph": self.graph, "seq_len": self.seq_len, "heads": self.heads,
                "layers": self.layers, "precision": self.precision}


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, PretrainConfig)
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")


def config_from_args(args: argparse.Namespace) -> PretrainConfig:
    return dataclass_from_args(PretrainConfig, args).validate()


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    results = pretrain(cfg, progress=getattr(args, "progress", True))
    print(format_results(results))
    print(f"wrote {Path(cfg.out) / 'results.json'}")
    return 0


# ---------------------------------------------------------------------- pieces
def lr_factor(step: int, total: int) -> float:
    """Multiplier of the peak LR at optimizer step ``step`` of ``total``."""
    warmup = max(1, int(WARMUP_FRACTION * total))
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return FINAL_LR_FRACTION + (1 - FINAL_LR_FRACTION) * 0.5 * (1 + math.cos(math.pi * progress))


def load_pretrain_dataset(path: str):
    from toolkit.offline.dataset import open_dataset

    dataset = open_dataset(path, splits=("train", "val"))
    for split in ("train", "val"):
        if not dataset.scene_indices(split):
            raise CrgnavError(f"{path} has no {split} scenes: pretraining needs train and val scenes")
    return dataset


def make_optimizer(params, lr: float, weight_decay: float):
    """Pretraining's optimizer (benchmarks/bench_pretrain.py times the same one). Fused: one
    pass over each parameter and no temporaries, measured ~5% more samples/s on 2 cores."""
    import torch

    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)


def batch_logits(model, dataset, windows: np.ndarray, targets: np.ndarray):
    """Action logits (B, 6) for sample windows (B, L): gather, represent, head at the last step."""
    from toolkit.models.inputs import gather

    obs = gather(dataset, windows, targets)  # (B, L, ...) frames
    # A few smoke-preset detections have a NaN mean depth (an empty depth box); one NaN
    # would poison every weight through the shared layers, so it reads as 0 ("unknown").
    obs.nodes.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
    rep = model.represent(obs)  # (B, 1, D)
    return model.action_head(rep, obs.target)[:, -1]  # (B, 6)


def validate(model, dataset, samples, batch_size: int) -> tuple[float, float]:
    """(mean cross-entropy, accuracy) of ``model`` on ``samples``."""
    import torch
    import torch.nn.functional as F

    model.eval()
    loss = torch.zeros(())
    correct = torch.zeros((), dtype=torch.int64)
    with torch.inference_mode():
        for i in range(0, len(samples), 4 * batch_size):
            sl = slice(i, i + 4 * batch_size)
            logits = batch_logits(model, dataset, samples.windows[sl], samples.targets[sl])
            labels = torch.from_numpy(samples.labels[sl])
            loss += F.cross_entropy(logits, labels, reduction="sum")
            correct += (logits.argmax(-1) == labels).sum()
    model.train()
    return float(loss) / len(samples), int(correct) / len(samples)


def _check_resume(ckpt: dict, cfg: PretrainConfig, model_cfg, dataset, path: Path) -> None:
    if ckpt.get("kind") != "pretrain":
        raise CrgnavError(f"{path} is a {ckpt.get('kind')!r} checkpoint, not a pretraining run")
    if ckpt["model_config"] != model_cfg.to_dict():
        old, new = ckpt["model_config"], model_cfg.to_dict()
        diff = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in new if old.get(k) != new.get(k))
        raise CrgnavError(f"cannot resume {path}: it has a different model config ({diff})")
    if ckpt.get("dataset_fingerprint") != dataset.fingerprint:
        raise CrgnavError(f"cannot resume {path}: it was trained on dataset config "
                          f"{ckpt.get('dataset_fingerprint')}, {dataset.path} has {dataset.fingerprint}")
    old = ckpt.get("pretrain_config", {})
    new = asdict(cfg)
    diff = [f"{k}: {old.get(k)!r} -> {v!r}" for k, v in new.items()
            if k not in PretrainConfig.RUNTIME_FIELDS and old.get(k) != v]
    if diff:
        raise CrgnavError(f"cannot resume {path}: different training options ({', '.join(diff)})")


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    from toolkit.io import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tb"))


# ---------------------------------------------------------------------- the run
def pretrain(cfg: PretrainConfig, progress: bool = True, stop_after: int | None = None) -> dict:
    """Run (or resume) pretraining; returns the results dict also written to results.json.

    ``stop_after=k`` stops after epoch k as if interrupted (no results.json): for tests of
    ``--resume``.
    """
    import torch
    import torch.nn.functional as F
    from tqdm.auto import tqdm

    from pretrain.trajectories import make_samples
    from toolkit.io import append_jsonl, ensure_writable_dir, load_torch, write_json
    from toolkit.models import ModelConfig, build_model
    from toolkit.models.checkpoint import save_checkpoint

    cfg.validate()
    out = Path(cfg.out)
    ensure_writable_dir(out / "log.jsonl")
    last_path, best_path, log_path = out / "last.pt", out / "best.pt", out / "log.jsonl"
    if not cfg.resume and not cfg.force and last_path.exists():
        raise CrgnavError(f"{out} already holds a run (last.pt): use --resume, --force or another --out")
    if cfg.resume and not last_path.exists():
        raise CrgnavError(f"--resume: {last_path} not found")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    dataset = load_pretrain_dataset(cfg.dataset)
    model_cfg = ModelConfig.for_dataset(dataset, **cfg.model_overrides())
    ckpt = None
    if cfg.resume:
        ckpt = load_torch(last_path)
        if not isinstance(ckpt, dict) or "model_config" not in ckpt:
            raise CrgnavError(f"{last_path} is not a crgnav pretraining checkpoint")
        _check_resume(ckpt, cfg, model_cfg, dataset, last_path)

    # DATA: trajectories regenerated from the seed (train and val scenes never mix)
    t0 = time.perf_counter()
    train = make_samples(dataset, "train", cfg.episodes, cfg.seq_len, [cfg.seed, 0], cfg.trajectories)
    val = make_samples(dataset, "val", cfg.val_episodes, cfg.seq_len, [cfg.seed, 1], "expert")
    digest = f"{train.digest()}-{val.digest()}"
    if ckpt is not None and ckpt.get("samples_digest") != digest:
        raise CrgnavError(f"cannot resume {last_path}: the regenerated samples differ from the run's "
                          "(the dataset's contents changed)")
    print(f"samples: {len(train)} train ({cfg.episodes} {cfg.trajectories} trajectories), "
          f"{len(val)} val ({cfg.val_episodes} expert trajectories) in {time.perf_counter() - t0:.1f}s")

    # MODEL, optimizer (extractor + action head; the policy is A3C's), schedule
    torch.manual_seed(cfg.seed)
    model = build_model(model_cfg, seed=cfg.seed)
    params = [p for n, p in model.named_parameters() if not n.startswith("policy_net.")]
    optimizer = make_optimizer(params, cfg.lr, cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train) / cfg.batch_size)
    total_steps = steps_per_epoch * cfg.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, total_steps))
    history: list[dict] = []
    best: dict | None = None
    start_epoch = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model_state"])
        optimizer.load_state_dict(ckpt["optimizer_state"])
        scheduler.load_state_dict(ckpt["scheduler_state"])
        torch.set_rng_state(ckpt["torch_rng_state"])
        history = list(ckpt["history"])
        best = ckpt.get("best")
        start_epoch = int(ckpt["epoch"])
        print(f"resuming {last_path} after epoch {start_epoch}")
    _write_jsonl(log_path, history)  # the log matches the checkpoint (drops rows of a lost epoch)
    writer = _tensorboard(out)
    model.train()

    def save(path: Path, epoch: int, metrics: dict) -> None:
        save_checkpoint(path, "pretrain", model, dataset, epoch=epoch, metrics=metrics,
                        optimizer_state=optimizer.state_dict(), scheduler_state=scheduler.state_dict(),
                        torch_rng_state=torch.get_rng_state(), history=history, best=best,
                        samples_digest=digest, pretrain_config=asdict(cfg))

    # TRAINING LOOP
    b_labels_all = torch.from_numpy(train.labels)
    for epoch in range(start_epoch, cfg.epochs):
        t_epoch = time.perf_counter()
        order = np.random.default_rng([cfg.seed, 2, epoch]).permutation(len(train))
        loss_sum = torch.zeros(())
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=None if progress else True, leave=False)
        for step in bar:
            mb = order[step * cfg.batch_size : (step + 1) * cfg.batch_size]
            logits = batch_logits(model, dataset, train.windows[mb], train.targets[mb])  # (B, 6)
            loss = F.cross_entropy(logits, b_labels_all[mb])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip, foreach=True)
            optimizer.step()
            scheduler.step()
            loss_sum += loss.detach() * len(mb)
            if step % 25 == 0:
                bar.set_postfix(loss=f"{loss.item():.3f}")
        bar.close()
        train_loss = float(loss_sum) / len(train)
        val_loss, val_acc = validate(model, dataset, val, cfg.batch_size)
        row = {"epoch": epoch + 1, "train_loss": round(train_loss, 5), "val_loss": round(val_loss, 5),
               "val_accuracy": round(val_acc, 5), "lr": optimizer.param_groups[0]["lr"],
               "seconds": round(time.perf_counter() - t_epoch, 2)}
        history.append(row)
        if best is None or val_acc > best["val_accuracy"]:
            best = row
            save(best_path, epoch + 1, row)
        save(last_path, epoch + 1, row)
        append_jsonl(log_path, row)
        if writer is not None:
            for key in ("train_loss", "val_loss", "val_accuracy", "lr"):
                writer.add_scalar(key, row[key], epoch + 1)
            writer.flush()
        print(f"epoch {row['epoch']:>3}  train_loss {train_loss:.4f}  val_loss {val_loss:.4f}  "
              f"val_acc {val_acc:.4f}  lr {row['lr']:.2e}  {row['seconds']:.1f}s", flush=True)
        if stop_after is not None and epoch + 1 >= stop_after and epoch + 1 < cfg.epochs:
            if writer is not None:
                writer.close()
            return {"interrupted_after": epoch + 1, "history": history}
    if writer is not None:
        writer.close()

    results = {
        "final": history[-1],
        "best": best,
        "history": history,
        "train_samples": len(train),
        "val_samples": len(val),
        "chance_accuracy": float(np.bincount(val.labels, minlength=6).max() / len(val)),
        "checkpoints": {"last": str(last_path), "best": str(best_path)},
        "dataset": str(cfg.dataset),
        "dataset_fingerprint": dataset.fingerprint,
        "model_config": model_cfg.to_dict(),
        "pretrain_config": asdict(cfg),
    }
    write_json(out / "results.json", results)
    return results


def format_results(results: dict) -> str:
    """A small table: every epoch, then the best."""
    lines = [f"{'epoch':>5} {'train_loss':>10} {'val_loss':>9} {'val_acc':>8} {'lr':>9} {'sec':>6}"]
    for r in results["history"]:
        lines.append(f"{r['epoch']:>5} {r['train_loss']:>10.4f} {r['val_loss']:>9.4f} "
                     f"{r['val_accuracy']:>8.4f} {r['lr']:>9.2e} {r['seconds']:>6.1f}")
    b = results["best"]
    lines.append(f"best: epoch {b['epoch']}, val accuracy {b['val_accuracy']:.4f} "
                 f"(majority-class {results['chance_accuracy']:.3f}) -> {results['checkpoints']['best']}")
    return "\n".join(lines)
