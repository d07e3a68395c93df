"""The fine-tuning config: :class:`FinetuneConfig`, every ``toolkit finetune`` flag in one
frozen dataclass (its field help texts are the command's ``--help``; ``asdict`` goes into
every checkpoint). Imported by the trainer, the workers and the benchmarks alike.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

from toolkit.acting import ACTING_MODES
from toolkit.errors import CrgnavError
from toolkit.limits import check_workers
from toolkit.models.config import VARIANTS


def _help(text: str, **kw: Any) -> Any:
    return field(metadata={"help": text}, **kw)


@dataclass(frozen=True)
class FinetuneConfig:
    """Everything a fine-tuning run depends on; ``asdict`` goes into every checkpoint."""

    dataset: str = _help("dataset file (HDF5) with train and val scenes", default="")
    out: str = _help("output folder: log.jsonl, best.pt, last.pt", default="runs/finetune")
    init: str | None = _help("pretrained checkpoint (toolkit pretrain): its extractor and model "
                             "config are used; without it the model starts from scratch", default=None)
    model: str | None = _help("architecture without --init: crg-tsr (default), baseline or detection", default=None)
    crg: bool = _help("learned category relation graph (--no-crg: identity adjacency)", default=True)
    temporal: bool = _help("temporal attention (--no-temporal: ablate)", default=True)
    spatial: bool = _help("spatial attention (--no-spatial: ablate)", default=True)
    region: bool = _help("region attention (--no-region: ablate)", default=True)
    graph: str | None = _help("adjacency: crg (default), distance, attention, recurrent", default=None)
    seq_len: int | None = _help("frames per window L (default 4)", default=None)
    heads: int | None = _help("attention heads (default 4)", default=None)
    layers: int | None = _help("layers of each attention module (default 2)", default=None)
    episodes: int | None = _help("stop after this many training episodes in all (default 1000 "
                                 "when --steps is not given)", default=None)
    steps: int | None = _help("stop after this many environment steps in all", default=None)
    workers: int = _help("worker processes (default: the number of CPU cores)",
                         default_factory=lambda: os.cpu_count() or 1)
    envs_per_worker: int = _help("environments each worker steps in lockstep and acts on in one batched "
                                 "forward pass (A2C/PAAC-style batched A3C workers); 8 x 2 workers = "
                                 "the paper's 16 episodes in flight", default=8)
    lr: float = _help("learning rate of the shared Adam. The paper's 1e-4 is right for the recipe "
                      "(--freeze-extractor: the policy LSTM alone learns). Without it every update also "
                      "moves the extractor that the behaviour-cloning head reads, and val SR stays "
                      "flat even at 1e-5 (docs/design.md, 'A3C on the policy alone')", default=1e-4)
    num_steps: int = _help("steps per rollout before an update (ends earlier at the episode's end)",
                           default=20)
    gamma: float = _help("discount factor", default=0.99)
    tau: float = _help("GAE lambda (1.0: n-step returns minus the value)", default=1.0)
    entropy_beta: float = _help("entropy bonus weight", default=0.01)
    value_coef: float = _help("value loss weight", default=0.5)
    freeze_extractor: bool = _help("train only the policy (LSTM, actor, critic): the extractor and the "
                                   "pretraining heads keep their --init weights, and the update skips "
                                   "the extractor's backward", default=False)
    value_warmup: int = _help("each worker's first N updates train the critic alone (the policy loss is "
                              "off), so the first policy gradients use a critic that has seen returns",
                              default=0)
    max_grad_norm: float = _help("clip each update's gradient norm to this", default=50.0)
    extractor_chunk: int = _help("windows per chunk of the update's extractor backward: its activations "
                                 "are held for this many windows at a time (peak memory), the gradient "
                                 "is the same; 20 splits the usual 8 envs x 20 steps in eight equal "
                                 "shapes (less memory per worker than 40 for about the same steps/s)",
                                 default=20)
    precision: str = _help("matmul precision of the extractor in the workers' update (the batched, "
                           "backpropagated pass): fp32, bf16 or auto (bf16 on CPUs with AMX)", default="auto")
    act_precision: str = _help("matmul precision of acting, validation and the update's policy (LSTM) pass: "
                               "fp32, bf16 or auto (small batches are fastest in fp32 on CPUs)", default="fp32")
    device: str = _help("where the learner side computes: each worker's local model (acting and the update's "
                        "forward and backward) and validation. auto (CUDA when present, else the CPU), cpu, "
                        "cuda or cuda:N; auto and cuda deal the workers out over the GPUs (under torchrun, "
                        "each rank's to its local GPU). The shared model and Adam stay in host shared memory",
                        default="auto")
    eval_every: int = _help("validate on the fixed val episodes every this many episodes",
                            default=200)
    eval_episodes: int | None = _help("validate on only the first K val episodes", default=None)
    acting: str = _help("how the agent acts in validation: sample (from the policy, as it is scored "
                        "by default) or greedy", default="sample")
    log_every: int = _help("write a train line to log.jsonl every this many episodes", default=10)
    seed: int = _help("seed of the model initialization and of the workers' episodes", default=0)
    sync_every: int = _help("under torchrun: every this many updates of its workers a rank averages its "
                            "model with the other ranks' (local SGD, rl/distributed.py)", default=10)
    resume: bool = _help("continue the run in --out from its last.pt", default=False)

    def validate(self) -> FinetuneConfig:
        problems = []
        for name in ("workers", "envs_per_worker", "num_steps", "eval_every", "log_every", "extractor_chunk",
                     "sync_every"):
            if getattr(self, name) < 1:
                problems.append(f"--{name.replace('_', '-')} must be at least 1")
        for name in ("episodes", "steps", "eval_episodes", "seq_len", "heads", "layers"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                problems.append(f"--{name.replace('_', '-')} must be at least 1")
        if self.lr <= 0 or self.max_grad_norm <= 0:
            problems.append("--lr and --max-grad-norm must be positive")
        if not 0 < self.gamma <= 1 or not 0 <= self.tau <= 1:
            problems.append("--gamma must be in (0, 1] and --tau in [0, 1]")
        for name in ("precision", "act_precision"):
            if getattr(self, name) not in ("fp32", "bf16", "auto"):
                problems.append(f"--{name.replace('_', '-')} must be fp32, bf16 or auto, got {getattr(self, name)!r}")
        if self.model is not None and self.model not in VARIANTS:
            problems.append(f"--model must be one of {', '.join(VARIANTS)}, got {self.model!r}")
        if self.acting not in ACTING_MODES:
            problems.append(f"--acting must be one of {', '.join(ACTING_MODES)}, got {self.acting!r}")
        if self.value_warmup < 0:
            problems.append(f"--value-warmup must be >= 0, got {self.value_warmup}")
        if self.freeze_extractor and not self.init and not self.resume:
            problems.append("--freeze-extractor keeps the --init weights: it needs --init")
        if self.seed < 0:
            problems.append(f"--seed must be >= 0, got {self.seed}")
        if problems:
            raise CrgnavError("; ".join(problems))
        check_workers(self.workers)
        return self

    def architecture(self) -> dict[str, Any]:
        """ModelConfig overrides asked for on the command line (only those given)."""
        arch: dict[str, Any] = {}
        if self.model is not None:
            arch["variant"] = self.model
        for name in ("crg", "temporal", "spatial", "region"):  # only the ablations given (--no-X)
            if not getattr(self, name):
                arch[name] = False
        if self.graph is not None:
            arch["graph"] = self.graph
        for name in ("seq_len", "heads", "layers"):
            if getattr(self, name) is not None:
                arch[name] = getattr(self, name)
        return arch
