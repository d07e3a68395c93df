"""The fine-tuning config: :class:`FinetuneConfig`, every ``toolkit finetune`` flag in one
frozen dataclass (field docstrings are the command's ``--help``; ``asdict`` goes into every
checkpoint), and the A3C loss's defaults (:mod:`rl.a3c` uses the same ones). Imported by the
trainer, the workers and the benchmarks alike.

The model's flags are :class:`~toolkit.models.config.ModelConfig`'s own fields, copied in by
:func:`~toolkit.cliconfig.options_of` as overrides: unset, the architecture is ``--init``'s
(or ModelConfig's default without it); ``--precision`` here is the update's numerics, not
a model field.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from toolkit.acting import ACTING_MODES
from toolkit.cliconfig import check_fields, option, options_of, source_values
from toolkit.errors import CrgnavError
from toolkit.limits import check_workers
from toolkit.models.config import PRECISIONS, ModelConfig
from toolkit.models.registry import MODEL_NAMES
from toolkit.offline.dataset import FEATURES_MODES

GAMMA = 0.99
TAU = 1.0
ENTROPY_BETA = 0.01
VALUE_COEF = 0.5


@dataclass(frozen=True)
@options_of(ModelConfig, exclude=("precision",), overrides=True, choices={"variant": MODEL_NAMES})
class FinetuneConfig:
    """Everything a fine-tuning run depends on; ``asdict`` goes into every checkpoint.

    The fields made with ``runtime=True`` say where and how the run computes, not what it
    learns, and the run's recipe hash (:func:`toolkit.provenance.run_recipe`) leaves them
    out, with ``seed``: the paths (``dataset`` and ``init`` enter the recipe by what they
    are, the dataset's recipe fingerprint and training rooms, ``--init``'s own recipe hash),
    ``out``, ``resume``/``force``, ``threads``, ``device``, ``features``, ``progress``,
    ``wandb``, ``log_every``, ``extractor_chunk`` (the same gradient in other pieces), the
    matmul ``precision`` and ``act_precision``, and ``workers``: like threads, how many
    processes share the work, whose default is the machine's core count (asynchronous
    updates make A3C's outcome depend on it as on the workers' scheduling; every checkpoint's
    ``finetune_config`` keeps it). The batch shape (``envs_per_worker``, ``num_steps``), the
    budget, the loss, ``sync_every`` and the validation that chooses ``best.pt``
    (``eval_every``, ``eval_episodes``, ``acting``) are the recipe."""

    dataset: str = option("", path=True, runtime=True)
    """dataset file (HDF5) with train and val scenes"""
    out: str = option("runs/finetune", path=True, runtime=True)
    """output folder: log.jsonl, best.pt, last.pt"""
    init: str | None = option(None, path=True, runtime=True)
    """pretrained checkpoint (toolkit pretrain): its extractor and model config are used;
    without it the model starts from scratch"""
    episodes: int | None = option(None, min=1)
    """stop after this many training episodes in all (default 1000 when --steps is not given)"""
    steps: int | None = option(None, min=1)
    """stop after this many environment steps in all"""
    workers: int = option(default_factory=lambda: os.cpu_count() or 1, min=1, runtime=True)
    """worker processes (default: the number of CPU cores)"""
    envs_per_worker: int = option(8, min=1, max=4096)
    """environments each worker steps in lockstep and acts on in one batched forward pass
    (A2C/PAAC-style batched A3C workers); 8 x 2 workers = the paper's 16 episodes in flight"""
    lr: float = option(1e-4, above=0.0, max=10.0)
    """learning rate of the shared Adam. The paper's 1e-4 is right for the recipe
    (--freeze-extractor: the policy LSTM alone learns). Without it every update also moves
    the extractor that the behaviour-cloning head reads, and val SR stays flat even at 1e-5
    (docs/design.md, 'A3C on the policy alone')"""
    num_steps: int = option(20, min=1, max=100_000)
    """steps per rollout before an update (ends earlier at the episode's end)"""
    gamma: float = option(GAMMA, above=0.0, max=1.0)
    """discount factor"""
    tau: float = option(TAU, min=0.0, max=1.0)
    """GAE lambda (1.0: n-step returns minus the value)"""
    entropy_beta: float = option(ENTROPY_BETA, min=0.0)
    """entropy bonus weight"""
    value_coef: float = option(VALUE_COEF, min=0.0)
    """value loss weight"""
    freeze_extractor: bool = False
    """train only the policy (LSTM, actor, critic; and a self-adapting kind's interaction
    loss, which only A3C trains): the extractor and the pretraining heads keep their --init
    weights, and the update skips the extractor's backward"""
    value_warmup: int = option(0, min=0)
    """each worker's first N updates train the critic alone (the policy loss is off), so the
    first policy gradients use a critic that has seen returns"""
    grad_clip: float = option(50.0, above=0.0)
    """clip each update's gradient norm to this"""
    extractor_chunk: int = option(20, min=1, max=100_000, runtime=True)
    """windows per chunk of the update's extractor backward: its activations are held for
    this many windows at a time (peak memory), the gradient is the same; 20 splits the usual
    8 envs x 20 steps in eight equal shapes (less memory per worker than 40 for about the
    same steps/s)"""
    precision: str = option("auto", choices=PRECISIONS, runtime=True)
    """matmul precision of the extractor in the workers' update (the batched, backpropagated
    pass): fp32, bf16 or auto (bf16 on CPUs with AMX)"""
    act_precision: str = option("fp32", choices=PRECISIONS, runtime=True)
    """matmul precision of acting, validation and the update's policy (LSTM) pass: fp32,
    bf16 or auto (small batches are fastest in fp32 on CPUs)"""
    device: str = option("auto", runtime=True)
    """where the learner side computes: each worker's local model (acting and the update's
    forward and backward) and validation. auto (CUDA when present, else the CPU), cpu, cuda
    or cuda:N; auto and cuda deal the workers out over the GPUs (under torchrun, each rank's
    to its local GPU). The shared model and Adam stay in host shared memory"""
    features: str = option("auto", choices=FEATURES_MODES, runtime=True)
    """where the backbone maps are read from: memory, file (on demand, for datasets larger
    than memory) or auto (memory when they fit); also the environment variable CRGNAV_FEATURES"""
    eval_every: int = option(200, min=1)
    """validate on the fixed val episodes every this many episodes"""
    eval_episodes: int | None = option(None, min=1)
    """validate on only K of the val episodes, spread evenly over the val rooms"""
    acting: str = option("sample", choices=ACTING_MODES)
    """how the agent acts in validation: sample (from the policy, as it is scored by
    default) or greedy"""
    log_every: int = option(10, min=1, runtime=True)
    """write a train line to log.jsonl every this many episodes"""
    seed: int = option(0, min=0)
    """seed of the model initialization and of the workers' episodes"""
    sync_every: int = option(10, min=1)
    """under torchrun: every this many updates of its workers a rank averages its model with
    the other ranks' (local SGD, rl/distributed.py)"""
    resume: bool = option(False, runtime=True)
    """continue the run in --out from its last.pt"""
    force: bool = option(False, runtime=True)
    """start afresh even if --out holds a run (overwrites it)"""
    progress: bool = option(True, runtime=True)
    """progress bar"""
    wandb: bool | None = option(None, runtime=True)
    """also log the scalars to Weights & Biases (pip install 'crgnav[wandb]'; project
    WANDB_PROJECT, default crgnav); default: the environment variable CRGNAV_WANDB"""
    threads: int = option(0, min=0, runtime=True)
    """torch CPU threads of the main process (validation); 0: the cores the workers leave
    free (at least 1). Each worker computes on one thread"""

    def validate(self) -> FinetuneConfig:
        check_fields(self)
        if self.freeze_extractor and not self.init and not self.resume:
            raise CrgnavError("--freeze-extractor keeps the --init weights: it needs --init")
        if self.resume and self.force:
            raise CrgnavError("--resume and --force contradict each other")
        check_workers(self.workers)
        if self.threads:
            check_workers(self.threads, "--threads")
        return self

    def model_overrides(self) -> dict[str, Any]:
        """The ModelConfig fields given on the command line (the rest come from --init)."""
        return source_values(self)
