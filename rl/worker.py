"""One A3C worker process: E environments acted in lockstep as one batched forward pass,
the rollouts recomputed in one batched pass, the gradients handed to the shared model.

Batched workers (the PAAC / A2C way of amortizing a forward pass over several environments,
here inside every asynchronous A3C worker): a batch-1 forward of the full CRG-TSR costs
about as much as a batch-4 one (the 4 x 16 MB of LSTM weights are read from memory per call
whatever the batch), so each worker steps ``--envs-per-worker`` environments together.

Per update (ALGO LOGIC):
1. sync: ``local.data.copy_(shared)`` (one copy: parameters are views of one flat buffer,
   :class:`rl.shared_adam.FlatParameters`);
2. act ``num_steps`` lockstep steps under ``torch.inference_mode()``: ONE ``gather`` of the E
   current windows of L frames, ONE batched ``represent`` + ``policy`` (batch E), one
   ``multinomial`` draw for all E; then each env steps. An env whose episode ends closes its
   rollout there (bootstrap 0 after Done, V(next state) when truncated) and starts a new
   episode at once, so one env's ``num_steps`` steps may hold several rollouts, each an A3C
   rollout of its own. After the last step one batched forward gives the bootstrap values
   V_T of the rollouts cut by ``num_steps`` (and of those truncated mid-way);
3. recompute every rollout of the update in one batched forward pass: the windows of all
   rollouts are packed as one batch of (W, L) frames (no padding for ``represent``), then
   ``policy`` runs over each env's rollouts laid end to end in one row (the LSTM state zeroed
   where an episode starts, the rows' first rollouts from their stored, detached states);
4. :func:`rl.a3c.batched_a3c_loss`: the sum of the rollouts' A3C losses (masked), one
   ``backward`` on the local model, clip the gradient norm;
5. hand-off: ``SharedAdam.step_with(local flat gradient)``: the gradient is bound to the shared
   flat parameter for that one step and unbound after it (never the aliasing trick of
   pytorch-a3c's ``ensure_shared_grads``, which silently accumulates once grads are zeroed
   to None), so no worker holds a second copy of the gradient.

The worker reports every update (and the episodes that ended in it) to the main process on
a queue: ``("rollout", rank, update_stats, [episode_stats, ...])``; on an exception it sends
``("error", rank, message, traceback)`` and exits with status 1; on a clean stop
``("exit", rank, None)``. The run's budget is checked at every episode end and every step,
so a worker stops mid-update once it is reached (its rollouts are cut there).

Testing hook: ``CRGNAV_RL_FAIL="RANK:N"`` makes worker RANK raise after N updates;
``"RANK:N:exit"`` makes it die without a word (``os._exit(3)``), like a killed process. It is
read by the main process (workers fork from a server started earlier) and passed along.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import dataclasses
import os
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from rl.a3c import LossTerms, a3c_loss, batched_a3c_loss
from rl.shared_adam import FlatParameters
from toolkit.constants import NUM_ACTIONS
from toolkit.env import OfflineNavEnv
from toolkit.models import ModelConfig, NavModel, build_model
from toolkit.models.inputs import gather

if TYPE_CHECKING:
    from rl.shared_adam import SharedAdam
    from rl.train import FinetuneConfig

NO_ACTION = NUM_ACTIONS  # row 6 of the action embedding: "no previous action"
FAIL_ENV = "CRGNAV_RL_FAIL"


@dataclass
class Rollout:
    """One A3C rollout of T steps of one env (one episode's stretch), enough to recompute it."""

    windows: np.ndarray  # (T, L) global state ids of each step's window, -1 = before the episode
    target: int
    prev_actions: np.ndarray  # (T,) int64, 6 = none (first step of an episode)
    actions: np.ndarray  # (T,) int64
    rewards: np.ndarray  # (T,) float32
    bootstrap: float  # V of the state after the last step; 0 after Done
    state: tuple[Tensor, Tensor] | None  # LSTM (h, c) at the start, each (layers, H); None = zeros
    logits: Tensor  # (T, 6) acting logits (for checks)
    values: Tensor  # (T,) acting values (for checks)
    terminated: bool
    truncated: bool
    env: int = 0  # which of the worker's envs played it (its rollouts of one batch share a row)
    reps: Tensor | None = None  # (T, D) acting representations F (the update's policy pass input)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])


def worker_model(config: ModelConfig, precision: str) -> NavModel:
    """A worker's local model: the shared architecture, its matmuls at ``precision``."""
    return build_model(dataclasses.replace(config, precision=precision))


class LocalModels:
    """A worker's local copy of the shared model: one flat buffer of parameters (and one of
    gradients), seen by two NavModels: ``train`` (the recompute, at ``precision``) and ``act``
    (acting, at ``act_precision``): a shallow copy of ``train`` holding the very same modules
    (NavModel reads its precision from ``config`` at every call), so no second set of weights.
    """

    def __init__(self, config: ModelConfig, precision: str, act_precision: str, freeze: bool = False) -> None:
        self.train = worker_model(config, precision)
        self.flat = FlatParameters(self.train)
        if freeze:  # only policy_net learns; the others' gradient views stay zero
            for name, p in self.train.named_parameters():
                if not name.startswith("policy_net."):
                    p.requires_grad_(False)
        self.train.policy_net.lstm.grad_in_place = True  # into the flat gradient, no temporaries
        self.act = self.train
        if act_precision != precision:
            self.act = copy.copy(self.train)  # the same submodules and parameters
            self.act.config = dataclasses.replace(self.train.config, precision=act_precision)

    def sync(self, shared: Tensor) -> None:
        self.flat.data.copy_(shared)


class VecActor:
    """Plays E training episodes in lockstep with one model, rollout batch by rollout batch.

    Per env it keeps the current window of L state ids (-1 before the episode's start), the
    target, the previous action and the LSTM state (row e of (layers, E, H)).
    """

    def __init__(self, model: NavModel, dataset, envs: list[OfflineNavEnv], seed: int) -> None:
        self.model = model
        self.dataset = dataset
        self.envs = envs
        self.length = model.config.seq_len
        self.generator = torch.Generator().manual_seed(seed)
        n = len(envs)
        self.window = np.full((n, self.length), -1, dtype=np.int64)
        self.targets = np.zeros(n, dtype=np.int64)
        self.prev = np.full(n, NO_ACTION, dtype=np.int64)
        self.state = model.initial_state(n)
        self.reward = np.zeros(n)
        self.infos: list[dict] = [{} for _ in range(n)]
        for e in range(n):
            self._begin(e, seed=seed + 104_729 * e)  # seed each env's RNG once, then let it run

    def _begin(self, e: int, seed: int | None = None) -> None:
        _, info = self.envs[e].reset(seed=seed)
        self.window[e] = -1
        self.window[e, -1] = info["state"]
        self.targets[e] = info["target_index"]
        self.prev[e] = NO_ACTION
        self.state[0][:, e] = 0.0
        self.state[1][:, e] = 0.0
        self.reward[e] = 0.0
        self.infos[e] = info

    def _forward(self, window: np.ndarray, targets: np.ndarray, prev: np.ndarray,
                 state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor], Tensor]:
        obs = gather(self.dataset, window, targets)  # (B, L) frames, one gather for all envs
        rep = self.model.represent(obs)  # (B, 1, D)
        logits, values, state = self.model.policy(rep, torch.from_numpy(prev)[:, None], obs.target, state)
        return logits[:, 0], values[:, 0], state, rep[:, 0]  # (B, 6), (B,), (h, c), (B, D)

    def episode_stats(self, e: int) -> dict[str, Any]:
        info = self.infos[e]
        return {"reward": float(self.reward[e]), "success": bool(info["success"]),
                "length": int(info["episode_length"]), "l_opt": int(info["l_opt"]),
                "room_type": info["room_type"]}

    def rollout(self, num_steps: int, stop: Callable[[int, int], bool] | None = None
                ) -> tuple[list[Rollout], list[dict[str, Any]]]:
        """Up to ``num_steps`` lockstep steps of all E envs: (rollouts, stats of the episodes
        that ended). ``stop(episodes_ended, steps_taken)`` (counts since its previous call) is
        asked after every episode end and every step; True ends the batch right there.
        """
        n, length = len(self.envs), self.length
        start_state = (self.state[0].clone(), self.state[1].clone())  # normal tensors: autograd-safe
        windows = np.empty((num_steps, n, length), dtype=np.int64)  # (T, E, L) preallocated
        targets = np.empty((num_steps, n), dtype=np.int64)
        prevs = np.empty((num_steps, n), dtype=np.int64)
        actions = np.empty((num_steps, n), dtype=np.int64)
        rewards = np.zeros((num_steps, n), dtype=np.float32)
        logits_buf = torch.empty(num_steps, n, NUM_ACTIONS)
        values_buf = torch.empty(num_steps, n)
        reps_buf: Tensor | None = None  # (T, E, D), allocated at the first step
        begin = [0] * n  # step where each env's open rollout began
        begin_state: list[tuple[Tensor, Tensor] | None] = [(start_state[0][:, e], start_state[1][:, e])
                                                           for e in range(n)]
        end = [num_steps] * n  # one past each env's last step of this batch
        closed = []  # (env, begin, end, start state, terminated, truncated), in order
        truncated_rows = []  # (window, target, prev action, h, c): their V(next state) comes last
        episodes: list[dict[str, Any]] = []
        with torch.inference_mode():
            for t in range(num_steps):
                logits, values, (h, c), rep = self._forward(self.window, self.targets, self.prev, self.state)
                if reps_buf is None:
                    reps_buf = torch.empty(num_steps, n, rep.shape[-1])
                reps_buf[t] = rep
                drawn = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.generator)[:, 0]
                windows[t], targets[t], prevs[t] = self.window, self.targets, self.prev
                actions[t] = drawn.numpy()
                logits_buf[t], values_buf[t] = logits, values
                stepped, halted = n, False
                for e, a in enumerate(drawn.tolist()):
                    _, reward, terminated, truncated, info = self.envs[e].step(a)
                    rewards[t, e] = reward
                    self.reward[e] += reward
                    self.infos[e] = info
                    self.prev[e] = a
                    self.state[0][:, e], self.state[1][:, e] = h[:, e], c[:, e]
                    if not terminated:  # Done keeps the state: the evaluator's history convention
                        self.window[e, :-1] = self.window[e, 1:]
                        self.window[e, -1] = info["state"]
                    if terminated or truncated:
                        closed.append((e, begin[e], t + 1, begin_state[e], bool(terminated), bool(truncated)))
                        if truncated:
                            truncated_rows.append((self.window[e].copy(), int(self.targets[e]), a,
                                                   h[:, e].clone(), c[:, e].clone()))
                        episodes.append(self.episode_stats(e))
                        self._begin(e)
                        begin[e], begin_state[e] = t + 1, None
                        if stop is not None and stop(1, 0):
                            stepped, halted = e + 1, True
                            break
                for e in range(stepped, n):  # not stepped at t: their rollouts end before it
                    end[e] = t
                if halted or (stop is not None and stop(0, stepped)):
                    for e in range(stepped):
                        end[e] = t + 1
                    break
            # ALGO LOGIC: one batched pass for V_T of the rollouts cut here and of the truncated ones
            still_open = [(e, begin[e], end[e], begin_state[e]) for e in range(n) if end[e] > begin[e]]
            rows = [(self.window[e], int(self.targets[e]), int(self.prev[e]), self.state[0][:, e],
                     self.state[1][:, e]) for e, *_ in still_open] + truncated_rows
            bootstrap: list[float] = []
            if rows:
                window, target, prev, h, c = zip(*rows, strict=True)
                _, values, _, _ = self._forward(np.stack(window), np.array(target), np.array(prev),
                                                (torch.stack(h, 1), torch.stack(c, 1)))
                bootstrap = values.tolist()
        boot_truncated = iter(bootstrap[len(still_open):])
        rollouts = []
        for e, b, stop_at, state, terminated, truncated in closed:
            boot = next(boot_truncated) if truncated else 0.0
            rollouts.append(Rollout(windows[b:stop_at, e], int(targets[b, e]), prevs[b:stop_at, e],
                                    actions[b:stop_at, e], rewards[b:stop_at, e], boot, state,
                                    logits_buf[b:stop_at, e], values_buf[b:stop_at, e], terminated, truncated,
                                    e, reps_buf[b:stop_at, e]))
        for (e, b, stop_at, state), boot in zip(still_open, bootstrap, strict=False):
            rollouts.append(Rollout(windows[b:stop_at, e], int(targets[b, e]), prevs[b:stop_at, e],
                                    actions[b:stop_at, e], rewards[b:stop_at, e], boot, state,
                                    logits_buf[b:stop_at, e], values_buf[b:stop_at, e], False, False,
                                    e, reps_buf[b:stop_at, e]))
        return rollouts, episodes


def _packed_windows(rollouts: list[Rollout]) -> tuple[np.ndarray, np.ndarray]:
    """The W = sum T_s windows (W, L) of all rollouts, packed, and each window's target (W,)."""
    lengths = [r.num_steps for r in rollouts]
    targets = np.repeat(np.array([r.target for r in rollouts], dtype=np.int64), lengths)
    return np.concatenate([r.windows for r in rollouts]), targets


def policy_rows(rollouts: list[Rollout]) -> list[list[int]]:
    """Rollouts laid end to end in rows for one LSTM pass: each env's rollouts, in order, share
    a row (their lengths add up to at most the batch's ``num_steps``), the state zeroed where
    an episode starts inside it; a rollout that carries a stored state opens a row of its own.
    So the pass runs over about E rows of ``num_steps`` instead of S rollouts padded to the
    longest, which with short episodes was several times the real steps."""
    rows: list[list[int]] = []
    open_row: dict[int, int] = {}
    for i, r in enumerate(rollouts):
        if r.state is not None or r.env not in open_row:
            open_row[r.env] = len(rows)
            rows.append([])
        rows[open_row[r.env]].append(i)
    return rows


def policy_pass(model: NavModel, rollouts: list[Rollout], rep: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Logits (S, T, 6), values (S, T) and mask (S, T) of S rollouts (T the longest) from their
    packed representations ``rep`` (W, D). The policy runs once over the rollouts laid out in
    :func:`policy_rows` (the rows' first rollouts from their stored states, zeros for one
    that starts an episode); the outputs are then scattered into the rollouts' (S, T) layout
    that :func:`rl.a3c.batched_a3c_loss` reads.
    """
    lengths = [r.num_steps for r in rollouts]
    s, t = len(rollouts), max(lengths)
    rows = policy_rows(rollouts)
    width = max(sum(lengths[i] for i in row) for row in rows)
    packed_at = np.cumsum([0, *lengths])  # rollout i's steps are rep[packed_at[i] : packed_at[i + 1]]
    row_pos = np.empty(len(rep), dtype=np.int64)  # each packed step's position in the rows (R * width)
    reset = torch.zeros(len(rows), width, dtype=torch.bool)
    for k, row in enumerate(rows):
        step = 0  # where rollout i begins in row k
        for i in row:
            row_pos[packed_at[i] : packed_at[i + 1]] = np.arange(step, step + lengths[i]) + k * width
            reset[k, step] = step > 0
            step += lengths[i]
    pos = torch.from_numpy(row_pos)
    x = rep.new_zeros(len(rows) * width, rep.shape[-1]).index_copy(0, pos, rep)
    prev = torch.full((len(rows) * width,), NO_ACTION, dtype=torch.int64)
    prev[pos] = torch.from_numpy(np.concatenate([r.prev_actions for r in rollouts]))
    targets = torch.zeros(len(rows) * width, dtype=torch.int64)
    targets[pos] = torch.from_numpy(np.repeat([r.target for r in rollouts], lengths))
    layers, hidden = model.config.lstm_layers, model.config.hidden
    zeros = torch.zeros(layers, hidden)
    first = [rollouts[row[0]].state for row in rows]
    h = torch.stack([zeros if st is None else st[0] for st in first], 1)  # (layers, R, H)
    c = torch.stack([zeros if st is None else st[1] for st in first], 1)
    logits, values, _ = model.policy(x.view(len(rows), width, -1), prev.view(len(rows), width),
                                     targets.view(len(rows), width), (h, c), reset)
    mask = torch.arange(t)[None, :] < torch.tensor(lengths)[:, None]  # (S, T)
    at_mask = mask.flatten().nonzero()[:, 0]  # the rollouts' real steps in (S, T), in packed order
    out_logits = logits.new_zeros(s * t, logits.shape[-1]).index_copy(0, at_mask, logits.flatten(0, 1)[pos])
    out_values = values.new_zeros(s * t).index_copy(0, at_mask, values.flatten()[pos])
    return out_logits.view(s, t, -1), out_values.view(s, t), mask


def recompute(model: NavModel, dataset, rollouts: list[Rollout]) -> tuple[Tensor, Tensor, Tensor]:
    """Logits, values and mask of S rollouts in one batched pass (the reference form of the
    update: ``represent`` over the W packed windows, each step's output depends on its own
    window only, so nothing is padded there; then :func:`policy_pass`)."""
    windows, targets = _packed_windows(rollouts)
    rep = model.represent(gather(dataset, windows, targets))[:, 0]  # (W, D)
    return policy_pass(model, rollouts, rep)


def _losses(logits: Tensor, values: Tensor, mask: Tensor, rollouts: list[Rollout], cfg: FinetuneConfig) -> LossTerms:
    actions = torch.zeros(mask.shape, dtype=torch.int64)
    rewards = torch.zeros(mask.shape)
    actions[mask] = torch.from_numpy(np.concatenate([r.actions for r in rollouts]))
    rewards[mask] = torch.from_numpy(np.concatenate([r.rewards for r in rollouts]))
    bootstrap = torch.tensor([r.bootstrap for r in rollouts])
    return batched_a3c_loss(logits, values, actions, rewards, mask, bootstrap, cfg.gamma, cfg.tau,
                            cfg.entropy_beta, cfg.value_coef)


def chunked_backward(model: NavModel, dataset, rollouts: list[Rollout], cfg: FinetuneConfig,
                     policy_model: NavModel | None = None, value_only: bool = False) -> LossTerms:
    """The A3C loss and its gradients (accumulated into ``model``) with the extractor's
    activations held for ``cfg.extractor_chunk`` windows at a time, not all W.

    The policy pass starts from the representations F that acting already computed with the
    same parameters (``Rollout.reps``, a leaf here); its backward gives dLoss/dF, which is then
    pushed through ``represent`` chunk by chunk. The same gradient as backpropagating the
    whole recompute (:func:`rollout_loss`) up to float summation order, for the same work (one
    extractor forward + backward per window) and a fraction of the peak memory.

    ``policy_model`` (default ``model``) runs the policy pass: the worker passes its acting
    model (the same parameters at ``act_precision``). Measured on the 2-core CPU: a bf16
    (oneDNN) LSTM pass over rollouts of ever-changing (S, T) shapes builds new kernels for
    every shape, 100+ MB per worker and still growing after dozens of updates; the
    extractor's chunks keep a few fixed shapes, so they stay in bf16.

    A frozen extractor (``--freeze-extractor``: its parameters do not require gradients) skips
    the extractor backward altogether. ``value_only`` (the value warm-up) backpropagates the
    critic's loss alone.
    """
    windows, targets = _packed_windows(rollouts)
    if any(r.reps is None for r in rollouts):
        with torch.no_grad():
            rep = model.represent(gather(dataset, windows, targets))[:, 0]
    else:
        rep = torch.cat([r.reps for r in rollouts])
    frozen = not any(p.requires_grad for p in model.extractor.parameters())
    rep = rep.detach().requires_grad_(not frozen)
    loss = _losses(*policy_pass(policy_model or model, rollouts, rep), rollouts, cfg)
    (cfg.value_coef * loss.value if value_only else loss.total).backward()
    if frozen or rep.grad is None:
        return loss
    grad, chunk = rep.grad, max(int(cfg.extractor_chunk), 1)
    for i in range(0, len(windows), chunk):
        part = model.represent(gather(dataset, windows[i : i + chunk], targets[i : i + chunk]))[:, 0]
        part.backward(grad[i : i + chunk])
    return loss


def rollout_loss(model: NavModel, dataset, rollouts: list[Rollout], cfg: FinetuneConfig) -> LossTerms:
    """The sum of the rollouts' A3C losses, from one batched recompute (graph kept whole)."""
    return _losses(*recompute(model, dataset, rollouts), rollouts, cfg)


def single_rollout_loss(model: NavModel, dataset, rollout: Rollout, cfg: FinetuneConfig) -> LossTerms:
    """The reference: one rollout recomputed alone, :func:`rl.a3c.a3c_loss` (for tests)."""
    logits, values, _ = recompute(model, dataset, [rollout])
    return a3c_loss(logits[0], values[0], torch.from_numpy(rollout.actions), torch.from_numpy(rollout.rewards),
                    rollout.bootstrap, cfg.gamma, cfg.tau, cfg.entropy_beta, cfg.value_coef)


def hand_off_gradients(local: LocalModels, optimizer: SharedAdam, max_grad_norm: float) -> float:
    """Clip the local gradients' norm, then step the shared Adam on the flat local gradient
    (:meth:`rl.shared_adam.SharedAdam.step_with`: bound for that step only, no copy).
    Parameters that A3C gives no gradient (the bc_head, when ``bc_prior`` is off) hand over
    zeros, so Adam leaves them exactly as they are. Returns the gradient norm before clipping.
    """
    norm = torch.nn.utils.clip_grad_norm_(local.train.parameters(), max_grad_norm, foreach=True)
    optimizer.step_with(local.flat.grad)  # the parameters' grads are views of this buffer
    return float(norm)


def update(local: LocalModels, optimizer: SharedAdam, dataset, rollouts: list[Rollout],
           cfg: FinetuneConfig, value_only: bool = False) -> dict[str, float]:
    """Steps 3-5: batched recompute with the chunked backward, explicit hand-off, shared Adam
    step. ``value_only``: the critic's loss alone (the value warm-up)."""
    local.flat.zero_grad()
    loss = chunked_backward(local.train, dataset, rollouts, cfg, policy_model=local.act, value_only=value_only)
    norm = hand_off_gradients(local, optimizer, cfg.max_grad_norm)
    return {"loss": loss.total.item(), "policy_loss": loss.policy.item(), "value_loss": loss.value.item(),
            "entropy": loss.entropy.item(), "grad_norm": norm, "steps": sum(r.num_steps for r in rollouts),
            "rollouts": len(rollouts)}


def failure_hook(rank: int) -> tuple[int, bool] | None:
    """The ``CRGNAV_RL_FAIL`` testing hook for worker ``rank`` (read in the main process)."""
    spec = os.environ.get(FAIL_ENV, "")
    parts = spec.split(":")
    if len(parts) < 2 or not parts[0].isdigit() or int(parts[0]) != rank:
        return None
    return int(parts[1]), len(parts) > 2 and parts[2] == "exit"


class Progress:
    """Run-wide counters in shared memory: ``[episodes, steps]``, updated under a lock.

    Workers add to them as they go (every step, every episode end) and stop themselves, mid
    rollout batch, once the budget is reached, so a busy main process (validating) never lets
    them run past it: at most one episode per other worker ends after the budget is reached.
    """

    def __init__(self, ctx, episodes: int = 0, steps: int = 0) -> None:
        self.counts = torch.tensor([episodes, steps], dtype=torch.int64).share_memory_()
        self.lock = ctx.Lock()

    def add(self, episodes: int, steps: int) -> None:
        with self.lock:
            self.counts[0] += episodes
            self.counts[1] += steps

    def reached(self, episodes: int | None, steps: int | None) -> bool:
        e, s = self.counts.tolist()
        return (episodes is not None and e >= episodes) or (steps is not None and s >= steps)


def _release_free_memory() -> None:
    """Give the heap's free pages back to the OS (glibc ``malloc_trim``): the recompute's
    activations (a few hundred MB at the peak) are freed after every update, but glibc keeps
    most of them mapped, which a worker's resident memory would otherwise hold on to."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to do
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def worker_context():
    """The multiprocessing context for workers: "forkserver" where available, else "spawn".

    A fork server imports torch (and this module) once; every worker is forked from it and
    shares those pages copy-on-write, instead of paying the ~290 MB of private memory that
    ``import torch`` costs each spawned interpreter. The server never runs an OpenMP region,
    so forking it is safe (plain fork of the main process is not, once it has run OpenMP
    threads). Its limit of 256 file descriptors per worker is far away: the model and the
    Adam state are four shared tensors (:class:`rl.shared_adam.FlatParameters`).
    """
    from torch import multiprocessing as mp

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["rl.forkserver_preload"])
        return ctx
    return mp.get_context("spawn")


def worker_main(rank: int, cfg: FinetuneConfig, model_config: ModelConfig, dataset, optimizer: SharedAdam,
                queue, stop, progress: Progress, budget: tuple[int | None, int | None], seed: int,
                fail: tuple[int, bool] | None = None) -> None:
    """Entry point of a worker process (see :func:`worker_context`).

    ``optimizer`` carries the shared flat parameters (``optimizer.flat``); ``budget``: the
    (episodes, steps) totals of the run (None = no limit on that one); ``fail``: the testing
    hook (:func:`failure_hook`).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    torch.set_num_threads(1)
    try:
        local = LocalModels(model_config, cfg.precision, cfg.act_precision, freeze=cfg.freeze_extractor)
        if local.flat.data.numel() != optimizer.flat.numel():
            raise RuntimeError(f"the shared model has {optimizer.flat.numel()} parameters, "
                               f"the worker's {local.flat.data.numel()}")
        envs = [OfflineNavEnv(dataset, split="train", copy_observations=False)
                for _ in range(cfg.envs_per_worker)]
        actor = VecActor(local.act, dataset, envs, seed)

        def halt(episodes: int, steps: int) -> bool:
            progress.add(episodes, steps)
            return stop.is_set() or progress.reached(*budget)

        updates = 0
        while not stop.is_set() and not progress.reached(*budget):
            local.sync(optimizer.flat.detach())
            rollouts, episodes = actor.rollout(cfg.num_steps, halt)
            stats = update(local, optimizer, dataset, rollouts, cfg, value_only=updates < cfg.value_warmup)
            del rollouts
            _release_free_memory()
            updates += 1
            queue.put(("rollout", rank, stats, episodes))
            if fail is not None and updates >= fail[0]:
                if fail[1]:
                    os._exit(3)
                raise RuntimeError(f"injected failure after {updates} updates ({FAIL_ENV})")
        queue.put(("exit", rank, None))
    except BaseException as exc:  # report, then die with a non-zero status
        last = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        queue.put(("error", rank, last, traceback.format_exc()))
        raise SystemExit(1) from None
