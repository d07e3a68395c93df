"""``toolkit finetune``: A3C over the offline graph, from the pretrained extractor or scratch.

    toolkit finetune --dataset smoke.h5 --init runs/pretrain/best.pt --workers 2 \
        --episodes 2000 --out runs/finetune
    toolkit evaluate --dataset smoke.h5 --split test --agent runs/finetune/best.pt --runs 5

The main process loads the dataset once (``share_memory()``: workers map it), holds the
shared model (its parameters are views of one shared flat buffer) and the
:class:`~rl.shared_adam.SharedAdam`, starts ``--workers`` processes from a fork server
(:func:`rl.worker.worker_main`; each steps ``--envs-per-worker`` environments in lockstep),
and collects their reports. ``--device`` puts the learner side on a GPU: every worker's local
model (acting, the update's forward and backward) and validation run there, while the shared
model and Adam stay in host shared memory (one host-to-device copy of the weights and one
device-to-host copy of the gradient per update; :class:`rl.update.LocalModels`). It writes to
``--out``:

- ``log.jsonl`` (the rows of every stage, ``toolkit/logs.py``: ``stage``, ``kind``, ``step``
  = environment steps, ``time``): one ``{"kind": "train", ...}`` line every ``--log-every`` episodes (means
  since the previous line of reward, success rate, episode length, losses, entropy, gradient
  norm; moving averages of the first three over the last 100 episodes, ``avg_episodes`` of
  them so far) and one ``{"kind": "val", ...}``
  line per validation; TensorBoard scalars in ``tb/`` too when ``tensorboard`` is installed
  (``train/loss``, ``val/sr``, ``val/spl``, ...: the names of every stage, ``toolkit/logs.py``),
  and in Weights & Biases with ``--wandb``.
- ``best.pt``: the checkpoint with the highest validation SR so far (the initial model is
  validated as step 0, so ``best`` never scores below it); ``last.pt``: the latest one.
  Both are written atomically and are ``toolkit evaluate --agent`` checkpoints.
- ``results.json`` at the end, with its provenance. The checkpoints and it carry the run's
  ``recipe`` and ``recipe_hash`` (:func:`toolkit.provenance.run_recipe`), chained to the
  ``--init`` checkpoint's recipe hash; a run resumed with another config (a longer budget)
  records ``resumed_from``, the recipe it was trained under until then.

``--init`` loads a ``toolkit pretrain`` checkpoint: its model config *is* the architecture
(model switches given on the command line must agree with it), and its ``extractor.*``,
``bc_head.*`` (and ``goal_head.*``) weights are loaded with ``strict=True`` into the same
modules. The policy LSTM, actor and critic (``policy_net``) start fresh: the
pretraining head is a feed-forward MLP with no recurrent state, so there is nothing of the
same shape to copy. With the model's ``bc_prior`` (the default) the actor's logits are added
to the bc_head's and the actor starts near zero, so step 0 plays the behaviour-cloning policy
and A3C fine-tunes the head with the rest; with ``bc_prior=False`` (the paper's setting) the
head gets no gradient and is carried along unchanged. ``--freeze-extractor`` (the recipe of
docs/design.md) trains ``policy_net`` alone: the extractor and the pretrained heads keep their
weights and the update skips the extractor backward (a self-adapting kind's interaction loss
is the exception: only A3C's meta-objective trains it, so it keeps learning,
:func:`toolkit.models.adaptation.meta_learned_parameters`). Without ``--init`` the whole model
starts from scratch (the paper's "without pre-training" row).

The folder's lifecycle is every training stage's (:class:`toolkit.runs.RunFolder`: one
writer, ``--resume`` / ``--force``, config.toml, log.jsonl + TensorBoard, best/last).
Ctrl-C stops the workers, saves ``last.pt`` and exits with status 130; ``--resume``
continues from ``last.pt`` (model, optimizer state, counters, best SR). A worker that dies is
reported as ``worker R died: ...``; the other workers are stopped, nothing is written over
the last good checkpoint, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import queue as queue_module
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rl.config import FinetuneConfig
from toolkit.cliconfig import add_dataclass_arguments, dataclass_from_args
from toolkit.errors import CrgnavError
from toolkit.logs import MOVING_AVERAGE_EPISODES


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, FinetuneConfig)


def config_from_args(args: argparse.Namespace) -> FinetuneConfig:
    return dataclass_from_args(FinetuneConfig, args).validate()


def run(args: argparse.Namespace) -> int:
    return finetune(config_from_args(args))


# ---------------------------------------------------------------------- model setup
def model_from_pretrain(path: str, dataset, arch: dict[str, Any], seed: int, ckpt: dict | None = None):
    """A NavModel with the pretrained extractor, bc_head (and goal_head) of ``path``;
    policy_net fresh. ``ckpt``: the checkpoint at ``path``, when the caller has loaded it.

    Explicit key mapping: ``<module>.<k>`` -> ``model.<module>.<k>`` for each of those modules,
    each loaded with ``strict=True``. Any mismatch is a CrgnavError.
    """
    from dataclasses import replace

    from toolkit.models import build_model
    from toolkit.models.checkpoint import check_compatible, checkpoint_config, load_checkpoint
    from toolkit.models.registry import with_all_options

    ckpt = load_checkpoint(path) if ckpt is None else ckpt
    if ckpt.get("kind") != "pretrain":
        hint = " (use --resume to continue a fine-tuning run)" if ckpt.get("kind") == "finetune" else ""
        raise CrgnavError(f"--init {path} is a {ckpt.get('kind')!r} checkpoint, expected 'pretrain'{hint}")
    cfg = checkpoint_config(ckpt, f"--init {path}")
    if "options" in arch:  # the kind's options as a run records them: all of them
        arch = {**arch, "options": with_all_options(replace(cfg, **arch)).options}
    wrong = {k: (getattr(cfg, k), v) for k, v in arch.items() if getattr(cfg, k) != v}
    if wrong:
        pairs = ", ".join(f"{k}={have!r} (asked {want!r})" for k, (have, want) in wrong.items())
        raise CrgnavError(f"--init {path} holds a different architecture: {pairs}; "
                          f"drop the model switches or pick a matching checkpoint")
    check_compatible(ckpt, dataset, f"--init {path}")  # the same observations; the rooms may differ
    model = build_model(cfg, seed=seed)
    state = ckpt["model_state"]
    modules = ("extractor", "bc_head", "goal_head") if cfg.goal_head else ("extractor", "bc_head")
    for module_name in modules:
        prefix = module_name + "."
        sub = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        if not sub:
            raise CrgnavError(f"--init {path} has no {module_name}.* weights")
        try:
            getattr(model, module_name).load_state_dict(sub, strict=True)
        except RuntimeError as exc:
            detail = " ".join(str(exc).split())[:240]
            raise CrgnavError(f"--init {path}: its {module_name} does not fit the model ({detail})") from None
    return model


def resumed_recipe(recipe: dict, ckpt: dict, source: Path) -> dict:
    """The recipe of a run resumed from ``ckpt`` (at ``source``) whose own config gives
    ``recipe``: the checkpoint's recipe when it is the same, else ``recipe`` with
    ``resumed_from``, the recipe hash it was trained under so far (the sha256 of ``source``
    when it records none): a run whose budget or loss changed on ``--resume`` is a run of
    neither recipe alone."""
    from toolkit.io import sha256_file
    from toolkit.provenance import recorded_recipe_hash

    before = ckpt.get("recipe")
    if isinstance(before, dict) and {k: v for k, v in before.items() if k != "resumed_from"} == recipe:
        return before
    return {**recipe, "resumed_from": recorded_recipe_hash(ckpt, source) or f"sha256:{sha256_file(source)}"}


def resumed_init_recipe(ckpt: dict, init: str | None, source: Path) -> str | None:
    """The ``--init`` recipe hash a fine-tuning checkpoint's recipe chains to (what a resumed
    run keeps, whatever became of the ``--init`` file since); for a checkpoint written before
    recipes were recorded, that of the ``--init`` file when it is still there."""
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.provenance import PARENT_RECIPE, parent_recipe_hash

    recipe = ckpt.get("recipe")
    if isinstance(recipe, dict) and "init" in recipe:
        parent = recipe["init"]
        if parent is not None and not (isinstance(parent, str) and PARENT_RECIPE.fullmatch(parent)):
            raise CrgnavError(f"{source}: its recipe's init {str(parent)[:40]!r} is not a recipe hash")
        return parent
    return parent_recipe_hash(load_checkpoint(init), init) if init and Path(init).is_file() else None


# ---------------------------------------------------------------------- logging
class Curves:
    """Training curves: per-episode stats and moving averages over 100 episodes, written to
    the run folder's log (and TensorBoard) every ``log_every`` episodes."""

    WINDOW = MOVING_AVERAGE_EPISODES

    def __init__(self, run, log_every: int, rank: int | None = None) -> None:
        """``rank``: under torchrun (rl/distributed.py), the rank whose curves these are; rows
        name it (rank r > 0 writes ``log.rank{r}.jsonl``, :class:`toolkit.runs.RunFolder`)."""
        self.run = run
        self.rank = rank
        self.log_every = log_every
        self.recent: deque[dict] = deque(maxlen=self.WINDOW)
        self.pending_episodes: list[dict] = []
        self.pending_updates: list[dict] = []

    def update(self, stats: dict) -> None:
        self.pending_updates.append(stats)

    def episodes(self, stats: list[dict], counters: dict) -> None:
        """The episodes one update ended (a batched worker may end several); a line is written
        when the episode counter crossed a multiple of ``log_every``."""
        self.recent.extend(stats)
        self.pending_episodes.extend(stats)
        done = counters["episodes"]
        if stats and done // self.log_every > (done - len(stats)) // self.log_every:
            self.flush(counters)

    def moving(self) -> dict[str, float]:
        n = max(len(self.recent), 1)
        return {"reward_avg": sum(e["reward"] for e in self.recent) / n,
                "sr_avg": sum(e["success"] for e in self.recent) / n,
                "length_avg": sum(e["length"] for e in self.recent) / n,
                "avg_episodes": len(self.recent)}

    def flush(self, counters: dict) -> None:
        eps, ups = self.pending_episodes, self.pending_updates
        if not eps and not ups:
            return
        row: dict[str, Any] = {"kind": "train", **counters, "time": round(time.time(), 1)}
        if self.rank is not None:
            row["rank"] = self.rank
        if eps:
            row.update(reward=_mean(eps, "reward"), success=_mean(eps, "success"), length=_mean(eps, "length"))
        for key in ("loss", "policy_loss", "value_loss", "entropy", "grad_norm"):
            if ups:
                row[key] = _mean(ups, key)
        row.update(self.moving())
        self.run.log(row, counters["steps"])  # train/loss, ... (toolkit/logs.py)
        self.pending_episodes, self.pending_updates = [], []

    def validation(self, row: dict) -> None:
        self.run.log(row, row["steps"])  # val/sr, val/spl, ...


def _mean(rows: list[dict], key: str) -> float:
    return float(sum(float(r[key]) for r in rows) / len(rows))


# ---------------------------------------------------------------------- the shared model
class Trainer:
    """Main-process side of a run: the dataset, the shared model and optimizer, validation
    and checkpoints (in the run folder ``run``)."""

    def __init__(self, cfg: FinetuneConfig, run, ctx=None) -> None:
        """``ctx``: this rank under torchrun (:func:`toolkit.distributed.init`); None: the one process."""
        import torch

        from rl.shared_adam import FlatParameters, SharedAdam
        from rl.update import device_precision, worker_model
        from rl.worker import worker_devices
        from toolkit.models import ModelConfig, build_model, fit_priors
        from toolkit.models.checkpoint import (
            check_same_dataset,
            load_checkpoint,
            model_from_checkpoint,
        )
        from toolkit.offline.dataset import open_dataset
        from toolkit.provenance import parent_recipe_hash, recipe_hash, run_recipe

        self.cfg = cfg
        self.ctx = ctx
        self.run = run
        self.started = time.perf_counter()
        self.elapsed_before = 0.0  # wall seconds of the run before this process (a resume)
        if not cfg.dataset:
            raise CrgnavError("--dataset is required")
        self.devices = worker_devices(cfg.device, cfg.workers, ctx.local_rank if ctx is not None else None)
        ds = open_dataset(cfg.dataset, splits=("train", "val"), features=cfg.features)
        if not ds.scene_indices("train"):
            raise CrgnavError(f"{cfg.dataset} has no train scenes")
        if len(ds.episodes.get("val", ())) == 0:
            raise CrgnavError(f"{cfg.dataset} has no val episodes to validate on")
        self.dataset = ds
        self.counters = {"episodes": 0, "steps": 0, "updates": 0}
        self.init_val: dict | None = None
        optimizer_state = None
        init_recipe = None  # the recipe hash of --init's checkpoint, which this run's chains to
        resumed = None
        if cfg.resume:
            ckpt = resumed = load_checkpoint(run.last, kind="finetune")
            init_recipe = resumed_init_recipe(ckpt, cfg.init, run.last)
            check_same_dataset(ckpt, ds, run.last)
            model = model_from_checkpoint(ckpt, ds, source=run.last)
            self.counters = {k: int(ckpt.get(k, 0)) for k in self.counters}
            if ckpt.get("best_val_sr") is not None:
                run.best = {"sr": ckpt["best_val_sr"]}
            self.init_val = ckpt.get("init_val")
            self.elapsed_before = float(ckpt.get("elapsed", 0.0))
            optimizer_state = ckpt.get("optimizer_state")
        elif cfg.init:
            init = load_checkpoint(cfg.init)
            model = model_from_pretrain(cfg.init, ds, cfg.model_overrides(), cfg.seed, ckpt=init)
            init_recipe = parent_recipe_hash(init, cfg.init)
        else:
            model = fit_priors(build_model(ModelConfig.for_dataset(ds, **cfg.model_overrides()), seed=cfg.seed), ds)
        self.model_config = model.config
        self.recipe = run_recipe("finetune", cfg, self.model_config, ds, init_recipe)  # up to the seed
        if resumed is not None:
            self.recipe = resumed_recipe(self.recipe, resumed, run.last)
        self.recipe_hash = recipe_hash(self.recipe)
        self.shared = model  # its parameters: views of one shared-memory buffer
        self.optimizer = SharedAdam(FlatParameters(model, share=True), lr=cfg.lr)
        if optimizer_state is not None:
            self.optimizer.load_state_dict(optimizer_state)
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr
        self.optimizer.share_memory()
        ds.share_memory()
        self.eval_model = build_model(self.model_config)  # snapshots to save (the model's own config)
        device = torch.device(self.devices[0])  # validation runs where the first worker does
        self.val_model = worker_model(self.model_config, device_precision(cfg.act_precision, device), device)

    def elapsed(self) -> float:
        """Wall seconds of the run, across resumes (loading included): time-to-SR curves."""
        return round(self.elapsed_before + time.perf_counter() - self.started, 1)

    @property
    def best_sr(self) -> float | None:
        return None if self.run.best is None else self.run.best["sr"]

    # -------------------------------------------------------------- validation
    def validate(self) -> dict:
        """Validate a snapshot of the shared weights; save last.pt (and best.pt if better)."""
        from toolkit.agents import policy_agent
        from toolkit.evaluate import evaluate_agent

        self.eval_model.load_state_dict(self.shared.state_dict())
        self.val_model.load_state_dict(self.eval_model.state_dict())
        agent = policy_agent(self.val_model.eval(), self.dataset)
        res = evaluate_agent(self.dataset, "val", agent, runs=1, seed=self.cfg.seed,
                             episodes_limit=self.cfg.eval_episodes, acting=self.cfg.acting)
        overall = {k: res["overall"][k] for k in ("sr", "spl", "sr_l5", "spl_l5")}
        overall["sr"] = overall["sr"] or 0.0
        improved = self.run.improves(overall)
        row = {"kind": "val", **self.counters, "time": round(time.time(), 1), "elapsed": self.elapsed(),
               **overall, "best": improved}
        self.save(self.run.last, overall)
        if improved:
            self.save(self.run.best_path, overall)
        return row

    def save(self, path: Path, val: dict | None) -> None:
        """Atomic checkpoint of the model in ``eval_model`` (a snapshot of the shared one)."""
        from toolkit.models.checkpoint import save_checkpoint

        save_checkpoint(path, "finetune", self.eval_model, self.dataset, **self.counters,
                        optimizer_state=self.optimizer.state_dict(), val=val, best_val_sr=self.best_sr,
                        init_val=self.init_val, finetune_config=dataclasses.asdict(self.cfg),
                        recipe=self.recipe, recipe_hash=self.recipe_hash, elapsed=self.elapsed())

    def stamp_best(self) -> None:
        """Record the run's recipe in best.pt when it was saved under another (before a
        ``--resume`` that changed the recipe): best.pt is this run's choice, among all its
        validations."""
        from toolkit.io import load_torch, save_torch

        if not self.run.best_path.is_file():
            return
        best = load_torch(self.run.best_path)
        if best.get("recipe_hash") != self.recipe_hash:
            save_torch(self.run.best_path, {**best, "recipe": self.recipe, "recipe_hash": self.recipe_hash})

    def save_last(self) -> None:
        self.eval_model.load_state_dict(self.shared.state_dict())
        self.save(self.run.last, None)

    def bc_val_sr(self) -> float | None:
        """Val SR of the --init checkpoint's own (behaviour-cloning) agent, for comparison."""
        from toolkit.agents import checkpoint_agent
        from toolkit.evaluate import evaluate_agent

        try:
            agent = checkpoint_agent(self.cfg.init, self.dataset)
        except CrgnavError as exc:
            print(f"note: not scoring the --init agent ({exc})", file=sys.stderr)
            return None
        res = evaluate_agent(self.dataset, "val", agent, runs=1, seed=self.cfg.seed,
                             episodes_limit=self.cfg.eval_episodes, acting=self.cfg.acting)
        return res["overall"]["sr"]

    # -------------------------------------------------------------- budget
    def limits(self) -> tuple[int | None, int | None]:
        """(episodes, steps) totals, 1000 episodes when neither is given; under torchrun this
        rank's share of them."""
        episodes, steps = self.cfg.episodes, self.cfg.steps
        if episodes is None and steps is None:
            episodes = 1000
        if self.ctx is None:
            return episodes, steps
        from rl.distributed import rank_share

        return rank_share(episodes, self.ctx), rank_share(steps, self.ctx)

    def budget(self) -> tuple[str, int]:
        """The unit and total the progress bar counts."""
        episodes, steps = self.limits()
        return ("steps", steps) if steps is not None else ("episodes", episodes)  # type: ignore[return-value]

    def done(self) -> bool:
        episodes, steps = self.limits()
        return ((episodes is not None and self.counters["episodes"] >= episodes)
                or (steps is not None and self.counters["steps"] >= steps))


# ---------------------------------------------------------------------- the workers
class WorkerDied(Exception):
    pass


class DeferredInterrupt:
    """Ctrl-C that never lands inside a read of the workers' queue.

    A KeyboardInterrupt raised between a message's header and its body leaves the pipe in
    the middle of a message, and every later read then waits for bytes that never come: the
    run hangs instead of saving. While :meth:`reading`, SIGINT is only recorded and raised as
    KeyboardInterrupt once the read is over; after :meth:`ignore` (the shutdown has begun) it
    is dropped. Outside the main thread (no signal handlers there) nothing changes.
    """

    def __init__(self) -> None:
        self._reading = self._pending = self._ignored = False
        self._previous = None

    def __enter__(self) -> DeferredInterrupt:
        import signal

        try:
            self._previous = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread
            self._previous = None
        return self

    def __exit__(self, *exc) -> None:
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)

    def _handler(self, signum, frame) -> None:
        if self._ignored:
            return
        if self._reading:
            self._pending = True
            return
        raise KeyboardInterrupt

    def ignore(self) -> None:
        self._ignored = True

    @contextlib.contextmanager
    def reading(self):
        self._reading = True
        try:
            yield
        finally:
            self._reading = False
            if self._pending and not self._ignored:
                self._pending = False
                raise KeyboardInterrupt


def _start_ignoring_sigint(procs) -> None:
    """Start the workers with SIGINT ignored (inherited across exec, kept by Python), so a
    Ctrl-C reaches only the main process, which stops them in order."""
    import signal

    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: nothing to protect
        previous = None
    try:
        for p in procs:
            p.start()
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


class WorkerPool:
    """The worker processes of a run and what they share with the main process: the report
    queue (``rl/worker.py`` says what a worker sends), the stop event and the run-wide
    counters. ``handle(msg)`` is given every report but the exits.

    The pool holds those objects for the workers' whole life: ``Process.start`` drops its
    arguments, and a lock garbage-collected here is unlinked before a worker starting later
    has opened it."""

    def __init__(self, processes: list, queue, stop, progress, handle: Callable[[tuple], None]) -> None:
        self.processes, self.queue, self.stop_event, self.handle = processes, queue, stop, handle
        self.progress = progress
        self.exited: set[int] = set()
        self.interrupt = DeferredInterrupt()

    def __enter__(self) -> WorkerPool:
        self.interrupt.__enter__()  # Ctrl-C never lands inside a queue read
        _start_ignoring_sigint(self.processes)
        return self

    def __exit__(self, *exc) -> None:
        self.interrupt.__exit__()

    @property
    def running(self) -> bool:
        return len(self.exited) < len(self.processes)

    def poll(self, timeout: float) -> None:
        """Handle the next report, if one comes within ``timeout`` s."""
        try:
            with self.interrupt.reading():
                msg = self.queue.get(timeout=timeout)
        except queue_module.Empty:
            return
        kind, rank = msg[0], msg[1]
        if kind == "error":
            raise WorkerDied(f"worker {rank} died: {msg[2]}", rank, msg[3])
        if kind == "exit":
            self.exited.add(rank)
            return
        self.handle(msg)

    def check_alive(self) -> None:
        """A worker that died without a word (killed) is a WorkerDied too."""
        for rank, p in enumerate(self.processes):
            if p.exitcode not in (None, 0) and rank not in self.exited:
                deadline = time.monotonic() + 1.0  # its error report may still be in the queue
                while time.monotonic() < deadline:
                    self.poll(0.1)
                code = p.exitcode
                how = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
                raise WorkerDied(f"worker {rank} died: {how} (no report)", rank, None)

    def stop(self, drain: bool) -> None:
        """Stop every worker (``drain``: their last reports still count), within 30 s."""
        self.stop_event.set()
        deadline = time.monotonic() + 30.0
        while any(p.is_alive() for p in self.processes) and time.monotonic() < deadline:
            try:
                if drain:
                    self.poll(0.1)
                else:
                    with self.interrupt.reading():
                        self.queue.get(timeout=0.1)
            except Exception:  # noqa: BLE001 - draining only
                pass
        for p in self.processes:
            if p.is_alive():
                p.terminate()
            p.join(timeout=5)


# ---------------------------------------------------------------------- the run
def finetune(cfg: FinetuneConfig, worker: Callable | None = None) -> int:
    """Run (or resume) fine-tuning; returns the exit status (0, 1: a worker died, 130: Ctrl-C).

    ``worker``: the worker process's entry (default :func:`rl.worker.worker_main`; a test
    passes one that fails on purpose).
    """
    import torch

    from rl.worker import worker_main
    from toolkit import distributed
    from toolkit.logs import wandb_wanted
    from toolkit.models.registry import import_model_kind
    from toolkit.runs import RunFolder

    cfg.validate()
    if cfg.model is not None:  # --model module:Class: the user's code, imported because it is named
        import_model_kind(cfg.model)
    # one thread in the main process: the workers own the cores (oversubscribed OpenMP
    # threads spin: validation becomes many times slower on a busy 2-core machine)
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 1) - cfg.workers))
    here = distributed.init("cpu")  # under torchrun: join the ranks (gloo), else the one process
    run = RunFolder(cfg.out, "finetune", "sr", resume=cfg.resume, force=cfg.force, main=here.is_main,
                    rank=here.rank if here.distributed else None, wandb=wandb_wanted(cfg.wandb))
    try:  # one run per --out (rank 0 holds it); a failed first run leaves no folder
        with run.claim():
            return FinetuneRun(cfg, here, run, worker or worker_main).train()
    finally:
        distributed.shutdown(here)
        torch.set_num_threads(threads)


class FinetuneRun:
    """One rank's training loop: validate the start, run the workers, validate as the
    episodes come in, stop at the budget, on Ctrl-C or when a worker dies."""

    def __init__(self, cfg: FinetuneConfig, here, run, worker: Callable) -> None:
        from toolkit.distributed import barrier

        self.cfg, self.here, self.run, self.worker = cfg, here, run, worker
        self.trainer = Trainer(cfg, run, here if here.distributed else None)
        barrier(here)  # every rank has checked --out before rank 0 writes there
        run.write_config(cfg)  # OUT/config.toml: --config it to repeat the run
        self.curves = Curves(run, cfg.log_every, here.rank if here.distributed else None)
        self.bar = None
        self.unit, self.total = self.trainer.budget()

    def validate_start(self) -> None:
        """Step 0: the initial model on the fixed val episodes (so best.pt >= the start)."""
        trainer = self.trainer
        row = trainer.validate()
        trainer.init_val = {k: row[k] for k in ("sr", "spl", "sr_l5", "spl_l5")}
        row["init"] = True
        bc_sr = trainer.bc_val_sr() if self.cfg.init else None
        if bc_sr is not None:
            trainer.init_val["bc_sr"] = row["bc_sr"] = bc_sr
        self.curves.validation(row)
        trainer.save(self.run.last, trainer.init_val)
        trainer.save(self.run.best_path, trainer.init_val)
        bc = "" if bc_sr is None else f" (the --init behaviour-cloning agent: {100 * bc_sr:.1f}%)"
        print(f"step 0: val SR {100 * (row['sr'] or 0):.1f}%{bc}", file=sys.stderr)

    def start_workers(self) -> WorkerPool:
        from rl.update import buffer_state
        from rl.worker import Progress, worker_context
        from toolkit.models.registry import registered_kinds

        trainer, cfg = self.trainer, self.cfg
        ctx = worker_context()
        queue, stop = ctx.Queue(), ctx.Event()
        progress = Progress(ctx, trainer.counters["episodes"], trainer.counters["steps"])
        base_seed = cfg.seed * 1_000_003 + trainer.counters["updates"]  # a resumed run sees new episodes
        base_seed += 104_729 * self.here.rank  # each rank its own episodes
        procs = [ctx.Process(target=self.worker, name=f"a3c-worker-{rank}", daemon=True,
                             args=(rank, cfg, trainer.model_config, trainer.dataset, trainer.optimizer,
                                   queue, stop, progress, trainer.limits(), base_seed + 7919 * rank,
                                   trainer.devices[rank], registered_kinds(), buffer_state(trainer.shared)))
                 for rank in range(cfg.workers)]
        return WorkerPool(procs, queue, stop, progress, self.report)

    def report(self, msg: tuple) -> None:
        """A worker's update: count it, log it, move the bar."""
        _, _, stats, episodes = msg
        trainer, bar = self.trainer, self.bar
        trainer.counters["steps"] += stats["steps"]
        trainer.counters["updates"] += 1
        self.curves.update(stats)
        if self.unit == "steps":
            bar.update(min(stats["steps"], max(self.total - bar.n, 0)))
        if episodes:
            trainer.counters["episodes"] += len(episodes)
            self.curves.episodes(episodes, dict(trainer.counters))
            if self.unit == "episodes":
                bar.update(min(len(episodes), max(self.total - bar.n, 0)))
            m = self.curves.moving()
            bar.set_postfix(sr=f"{100 * m['sr_avg']:.0f}%", len=f"{m['length_avg']:.1f}",
                            best=f"{100 * (trainer.best_sr or 0):.0f}%", refresh=False)

    def train(self) -> int:
        from tqdm.auto import tqdm

        from rl.distributed import LocalSGD

        cfg, here, trainer, run = self.cfg, self.here, self.trainer, self.run
        main = here.is_main
        if not cfg.resume and main:
            self.validate_start()
        if trainer.done():
            print(f"nothing to do: the budget is already reached ({trainer.counters})", file=sys.stderr)
            return 0
        sync = LocalSGD(here, trainer.optimizer.flat, cfg.sync_every, getattr(trainer.optimizer, "_lock", None)) \
            if here.distributed else None
        self.bar = tqdm(total=self.total, initial=min(trainer.counters[self.unit], self.total), unit=self.unit[:-1],
                        desc="finetune", dynamic_ncols=True, disable=None if main and cfg.progress else True)
        next_eval = (trainer.counters["episodes"] // cfg.eval_every + 1) * cfg.eval_every
        last_validated: dict | None = None
        row = {"sr": trainer.best_sr}
        with self.start_workers() as pool:
            try:
                while not trainer.done() and pool.running:
                    pool.poll(0.25)
                    pool.check_alive()
                    if sync is not None and sync.due(trainer.counters["updates"]):  # local SGD across ranks
                        sync.average(False, (trainer.counters["episodes"], trainer.counters["steps"]))
                    if main and trainer.counters["episodes"] >= next_eval:
                        next_eval += cfg.eval_every
                        self.curves.flush(dict(trainer.counters))
                        row = trainer.validate()
                        last_validated = dict(trainer.counters)
                        self.curves.validation(row)
                        self.bar.write(f"episode {row['episodes']}: val SR {100 * (row['sr'] or 0):.1f}%"
                                       + (" (best)" if row["best"] else ""))
                pool.stop(drain=True)  # their last updates count
            except WorkerDied as exc:
                self.bar.close()
                message, rank, tb = exc.args
                pool.stop(drain=False)
                if tb:
                    (run.out / f"worker-{rank}.traceback.txt").write_text(tb)
                print(f"toolkit finetune: error: {message}; stopped the other workers; {run.last} "
                      f"is the last good checkpoint", file=sys.stderr)
                return 1
            except KeyboardInterrupt:
                pool.interrupt.ignore()  # a second Ctrl-C must not cut the shutdown short
                self.bar.close()
                pool.stop(drain=True)
                self.curves.flush(dict(trainer.counters))
                if main:
                    trainer.save_last()
                print(f"toolkit finetune: interrupted; saved {run.last} "
                      f"({trainer.counters['episodes']} episodes, {trainer.counters['steps']} steps)", file=sys.stderr)
                return 130
        self.curves.flush(dict(trainer.counters))
        totals = {k: trainer.counters[k] for k in ("episodes", "steps")}
        if sync is not None:  # every rank ends with the mean model; the counts of all ranks
            totals = dict(zip(totals, (int(v) for v in sync.finish(tuple(totals.values()))), strict=True))
        self.bar.close()
        if not main:
            return 0
        if trainer.counters != last_validated:
            row = trainer.validate()
            self.curves.validation(row)
        everyone = "" if sync is None else f" ({totals['episodes']} episodes on {here.world_size} ranks)"
        print(f"done: {trainer.counters['episodes']} episodes, {trainer.counters['steps']} steps{everyone}; "
              f"final val SR {100 * (row['sr'] or 0):.1f}%, best {100 * (trainer.best_sr or 0):.1f}% "
              f"-> {run.best_path}")
        trainer.stamp_best()
        run.write_results({
            **dict(trainer.counters), "final_val": {k: row.get(k) for k in ("sr", "spl", "sr_l5", "spl_l5")},
            "best_val_sr": trainer.best_sr, "init_val": trainer.init_val,
            "best": str(run.best_path), "last": str(run.last),
            "world_size": here.world_size, "devices": sorted(set(trainer.devices)), "all_ranks": totals,
            "sync_rounds": 0 if sync is None else sync.rounds, "recipe": trainer.recipe},
            trainer.dataset, {"init": cfg.init}, recipe_hash=trainer.recipe_hash)
        return 0
