"""One A3C update of the shared model from a worker's batch of rollouts, and the local
models it runs on.

:func:`update` reads top to bottom (ALGO LOGIC):

1. recompute: the rollouts' logits and values with gradients. :func:`policy_pass` runs the
   policy (LSTM) once over each env's rollouts laid end to end in one row
   (:func:`rl.rollout.policy_rows`: the LSTM state zeroed where an episode starts, the rows'
   first rollouts from their stored, detached states) and scatters its outputs into the
   rollouts' (S, T) layout; the extractor of a kind with an episodic memory reads the
   memory acting recorded (``Rollout.memory``), so F is the one acting computed;
2. loss: :func:`batch_loss`, the sum of the rollouts' A3C losses (masked), plus, for a kind
   with a takeover hook (ORG+TPN), its imitation loss at the steps it claims, against the
   expert's optimal actions (:func:`pretrain.losses.takeover_loss`);
3. backward into the local flat gradient;
4. hand-off: clip the gradient norm, then ``SharedAdam.step_with(local flat gradient)``: the
   gradient is bound to the shared flat parameter for that one step and unbound after it
   (never the aliasing trick of pytorch-a3c's ``ensure_shared_grads``, which silently
   accumulates once grads are zeroed to None), so no worker holds a second gradient copy.

The speed paths sit behind one switch, :attr:`LocalModels.fast` (the workers' setting):

- fast: the policy pass starts from the representations F that acting already computed
  with the same parameters (``Rollout.reps``), and its dLoss/dF is pushed through the
  extractor ``extractor_chunk`` windows at a time (the same gradient for a fraction of the
  activations); the extractor runs at ``precision`` (bf16 where the CPU has AMX: its chunks
  keep a few fixed shapes), the policy pass at ``act_precision`` (fp32 by default: in bf16
  its ever-changing (S, T) shapes make oneDNN build kernels for every shape, and a worker's
  memory keeps growing); the LSTM adds its weights' gradients straight into the flat
  buffer (``StackedLSTM.grad_in_place``);
- reference (``fast=False``): everything in fp32, the whole recompute (extractor and
  policy) as one autograd graph, one ``backward``. tests/test_rl_update.py checks the two give the
  same gradient.
"""

from __future__ import annotations

import copy
import dataclasses
import io

import numpy as np
import torch
from torch import Tensor

from pretrain.losses import takeover_loss
from rl.a3c import LossTerms, batched_a3c_loss
from rl.config import FinetuneConfig
from rl.rollout import NO_ACTION, Rollout, packed_memory, packed_windows, policy_rows
from rl.shared_adam import FlatParameters, SharedAdam
from toolkit.device import to_device
from toolkit.models import ModelConfig, NavModel, build_model
from toolkit.models.adaptation import meta_learned_parameters
from toolkit.models.inputs import gather


def worker_model(config: ModelConfig, precision: str, device: torch.device | None = None,
                 buffers: bytes | None = None) -> NavModel:
    """A worker's local model: the shared architecture, its matmuls at ``precision``, on
    ``device`` (None: the CPU), with the shared model's persistent buffers (``buffers``, from
    :func:`buffer_state`: the priors a kind fitted on the training rooms)."""
    model = build_model(dataclasses.replace(config, precision=precision))
    if buffers is not None:
        model.load_state_dict(torch.load(io.BytesIO(buffers), weights_only=True), strict=False)
    return model if device is None else model.to(device)


def buffer_state(model: NavModel) -> bytes | None:
    """The model's persistent buffers (what ``state_dict`` holds beyond the parameters: a
    kind's fitted priors), serialized for the worker processes, which get the parameters
    through the shared flat buffer only; None for a model without any. Bytes, not tensors: a
    fork server would pass every tensor as a file descriptor."""
    params = {name for name, _ in model.named_parameters()}
    state = {k: v.detach().cpu() for k, v in model.state_dict().items() if k not in params}
    if not state:
        return None
    out = io.BytesIO()
    torch.save(state, out)
    return out.getvalue()


def device_precision(precision: str, device: torch.device) -> str:
    """``precision`` for an A3C worker on ``device``: ``auto`` on a GPU without bf16 (pre-Ampere,
    where autocast would be fp16) is fp32, since A3C's chunked backward takes no loss scaling;
    everything else unchanged (on the CPU always)."""
    from toolkit.device import autocast_dtype

    if device.type != "cpu" and precision == "auto" and autocast_dtype(device.type, precision) == torch.float16:
        return "fp32"
    return precision


class LocalModels:
    """A worker's local copy of the shared model: one flat buffer of parameters (and one of
    gradients), seen by two NavModels: ``train`` (the recompute, at ``precision``) and ``act``
    (acting and the update's policy pass, at ``act_precision``): a shallow copy of ``train``
    holding the very same modules (NavModel reads its precision from ``config`` at every
    call), so no second set of weights. ``fast=False`` (the reference update) runs both in
    fp32 and leaves the LSTM's gradients to autograd.

    ``device`` (``toolkit finetune --device``): where the local model acts and computes its
    update. The shared model and its Adam stay in host shared memory: :meth:`sync` copies the
    shared weights in (host to device) and :meth:`host_grad` hands the gradient back (device to
    a pinned host buffer), two P-sized copies per update. ``buffers``: the shared model's
    persistent buffers (:func:`buffer_state`), which the flat parameters do not carry.
    """

    def __init__(self, config: ModelConfig, precision: str, act_precision: str, freeze: bool = False,
                 fast: bool = True, device: torch.device | None = None, buffers: bytes | None = None) -> None:
        self.fast = fast
        self.device = torch.device("cpu") if device is None else device
        if not fast:
            precision = act_precision = "fp32"
        precision = device_precision(precision, self.device)
        act_precision = device_precision(act_precision, self.device)
        self.train = worker_model(config, precision, self.device, buffers)
        self.flat = FlatParameters(self.train)
        self._host_grad = None if self.device.type == "cpu" else torch.empty(
            self.flat.data.numel(), pin_memory=torch.cuda.is_available())
        if freeze:  # only policy_net (and a meta-learned interaction loss) learns; the others' gradient views stay zero
            meta = meta_learned_parameters(self.train)
            for name, p in self.train.named_parameters():
                if not name.startswith("policy_net.") and id(p) not in meta:
                    p.requires_grad_(False)
        self.train.policy_net.lstm.grad_in_place = fast  # into the flat gradient, no temporaries
        self.act = self.train
        if act_precision != precision:
            self.act = copy.copy(self.train)  # the same submodules and parameters
            self.act.config = dataclasses.replace(self.train.config, precision=act_precision)

    def sync(self, shared: Tensor) -> None:
        self.flat.data.copy_(shared)

    def host_grad(self) -> Tensor:
        """The flat gradient on the host, for the shared Adam (itself on the CPU)."""
        if self._host_grad is None:
            return self.flat.grad
        return self._host_grad.copy_(self.flat.grad)


def policy_pass(model: NavModel, rollouts: list[Rollout], rep: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Logits (S, T, 6), values (S, T) and mask (S, T) of S rollouts (T the longest) from their
    packed representations ``rep`` (W, D). The policy runs once over the rollouts laid out in
    :func:`policy_rows` (the rows' first rollouts from their stored states, zeros for one
    that starts an episode); the outputs are then scattered into the rollouts' (S, T) layout
    that :func:`rl.a3c.batched_a3c_loss` reads.
    """
    lengths = [r.num_steps for r in rollouts]
    s, t = len(rollouts), max(lengths)
    device = rep.device
    rows = policy_rows(rollouts)
    width = max(sum(lengths[i] for i in row) for row in rows)
    packed_at = np.cumsum([0, *lengths])  # rollout i's steps are rep[packed_at[i] : packed_at[i + 1]]
    row_pos = np.empty(len(rep), dtype=np.int64)  # each packed step's position in the rows (R * width)
    reset = torch.zeros(len(rows), width, dtype=torch.bool)  # built on the host, moved once
    for k, row in enumerate(rows):
        step = 0  # where rollout i begins in row k
        for i in row:
            row_pos[packed_at[i] : packed_at[i + 1]] = np.arange(step, step + lengths[i]) + k * width
            reset[k, step] = step > 0
            step += lengths[i]
    pos = torch.from_numpy(row_pos)
    prev = torch.full((len(rows) * width,), NO_ACTION, dtype=torch.int64)
    prev[pos] = torch.from_numpy(np.concatenate([r.prev_actions for r in rollouts]))
    targets = torch.zeros(len(rows) * width, dtype=torch.int64)
    targets[pos] = torch.from_numpy(np.repeat([r.target for r in rollouts], lengths))
    mask = torch.arange(t)[None, :] < torch.tensor(lengths)[:, None]  # (S, T)
    at_mask = mask.flatten().nonzero()[:, 0]  # the rollouts' real steps in (S, T), in packed order
    pos, prev, targets, reset, mask, at_mask = (a.to(device) for a in (pos, prev, targets, reset, mask, at_mask))
    x = rep.new_zeros(len(rows) * width, rep.shape[-1]).index_copy(0, pos, rep)
    layers, hidden = model.config.lstm_layers, model.config.hidden
    zeros = rep.new_zeros(layers, hidden, dtype=torch.float32)
    first = [rollouts[row[0]].state for row in rows]
    h = torch.stack([zeros if st is None else st[0] for st in first], 1)  # (layers, R, H)
    c = torch.stack([zeros if st is None else st[1] for st in first], 1)
    logits, values, _ = model.policy(x.view(len(rows), width, -1), prev.view(len(rows), width),
                                     targets.view(len(rows), width), (h, c), reset)
    out_logits = logits.new_zeros(s * t, logits.shape[-1]).index_copy(0, at_mask, logits.flatten(0, 1)[pos])
    out_values = values.new_zeros(s * t).index_copy(0, at_mask, values.flatten()[pos])
    return out_logits.view(s, t, -1), out_values.view(s, t), mask


def batch_loss(logits: Tensor, values: Tensor, mask: Tensor, rollouts: list[Rollout], cfg: FinetuneConfig) -> LossTerms:
    """The sum of the rollouts' A3C losses (:func:`rl.a3c.batched_a3c_loss`) from the
    :func:`policy_pass` outputs: actions, rewards and bootstraps laid out as (S, T)."""
    host_mask = mask.cpu()
    actions = torch.zeros(mask.shape, dtype=torch.int64)
    rewards = torch.zeros(mask.shape)
    actions[host_mask] = torch.from_numpy(np.concatenate([r.actions for r in rollouts]))
    rewards[host_mask] = torch.from_numpy(np.concatenate([r.rewards for r in rollouts]))
    bootstrap = torch.tensor([r.bootstrap for r in rollouts])
    actions, rewards, bootstrap = (a.to(mask.device) for a in (actions, rewards, bootstrap))
    return batched_a3c_loss(logits, values, actions, rewards, mask, bootstrap, cfg.gamma, cfg.tau,
                            cfg.entropy_beta, cfg.value_coef)


def expert_sets(dataset, windows: np.ndarray, targets: np.ndarray, device: torch.device) -> Tensor:
    """(W, 6) bool: the expert's optimal actions at the windows' current states."""
    from toolkit.offline.expert import optimal_action_sets

    return torch.from_numpy(optimal_action_sets(dataset, windows[:, -1], targets)).to(device)


def update(local: LocalModels, optimizer: SharedAdam, dataset, rollouts: list[Rollout],
           cfg: FinetuneConfig, value_only: bool = False) -> dict[str, float]:
    """One A3C update: recompute -> loss -> backward -> hand-off to the shared Adam (module
    docstring). ``value_only``: the critic's loss alone (the value warm-up). A frozen
    extractor (``--freeze-extractor``: its parameters do not require gradients) gets no
    backward at all. Returns the update's stats for the trainer's log."""
    model = local.train
    frozen = not any(p.requires_grad for p in model.extractor.parameters())
    windows, targets = packed_windows(rollouts)  # (W, L), (W,): every step's window, packed
    memory = packed_memory(rollouts)  # (W, M): the episodic memory acting read; None without one
    local.flat.zero_grad()

    # ALGO LOGIC: recompute the logits and values of every rollout, with gradients
    if local.fast:  # from acting's F (a leaf here); its gradient goes through the extractor below
        rep = torch.cat([r.reps for r in rollouts]).detach().requires_grad_(not frozen)  # (W, D)
        policy_model = local.act
    else:  # the whole recompute as one graph
        obs = to_device(gather(dataset, windows, targets), local.device)
        rep = model.represent(obs, memory=memory)[:, 0]  # (W, D)
        policy_model = model
    logits, values, mask = policy_pass(policy_model, rollouts, rep)  # (S, T, 6), (S, T), (S, T)

    # ALGO LOGIC: the A3C loss and its gradient
    loss = batch_loss(logits, values, mask, rollouts, cfg)
    objective = cfg.value_coef * loss.value if value_only else loss.total
    if not local.fast and model.takes_over and not value_only and not frozen:  # the kind's own policy
        objective = objective + takeover_loss(model, obs, expert_sets(dataset, windows, targets, local.device))
    objective.backward()
    if local.fast and rep.grad is not None:  # dLoss/dF through the extractor, chunk by chunk
        grad, chunk = rep.grad, cfg.extractor_chunk
        for i in range(0, len(windows), chunk):
            obs = to_device(gather(dataset, windows[i : i + chunk], targets[i : i + chunk]), local.device)
            part = model.represent(obs, memory=None if memory is None else memory[i : i + chunk])[:, 0]
            if model.takes_over and not value_only:  # ALGO LOGIC: the kind's own policy, by imitation
                own = takeover_loss(model, obs, expert_sets(dataset, windows[i : i + chunk], targets[i : i + chunk],
                                                            local.device))
                torch.autograd.backward([part, own], [grad[i : i + chunk], torch.ones_like(own)])
            else:
                part.backward(grad[i : i + chunk])

    # ALGO LOGIC: hand-off: clip, then step the shared Adam on the flat local gradient (the
    # parameters' grads are views of it; those A3C gives no gradient hand over zeros, so Adam
    # leaves them exactly as they are)
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip, foreach=True)
    optimizer.step_with(local.host_grad())
    return {"loss": loss.total.item(), "policy_loss": loss.policy.item(), "value_loss": loss.value.item(),
            "entropy": loss.entropy.item(), "grad_norm": float(norm), "steps": sum(r.num_steps for r in rollouts),
            "rollouts": len(rollouts)}
