"""Flat parameter buffers and ``SharedAdam``: Adam whose state lives in shared memory.

:class:`FlatParameters` rebinds every parameter of a model to a view of ONE contiguous fp32
buffer (and every gradient to a view of one flat gradient buffer). That makes the A3C
plumbing a handful of whole-buffer operations instead of a loop over ~120 tensors:

- the shared model is one shared-memory tensor (``FlatParameters(model, share=True)``);
- a worker's sync is one ``local.data.copy_(shared)``;
- the gradient hand-off is one explicit ``step_with(local_flat_grad)``;
- the shared Adam steps one flat tensor, with its two moments one shared tensor each.

It is also what lets workers start from a fork server (which shares the ~290 MB of private
memory that ``import torch`` costs each spawned interpreter): a fork server passes shared
tensors as file descriptors over a socket, at most 256 per process, and the model plus a
per-parameter Adam state would be ~400 tensors; flat, they are four.

:class:`SharedAdam` is ``torch.optim.Adam`` over the one flat parameter, in its fused
implementation (``fused=True``: one pass over the buffers and no temporaries; several times
faster than the per-tensor loop for 8.9M parameters on one thread). Adam is elementwise, so
one step over the flat buffer equals one ``torch.optim.Adam`` step over the model's
parameters; the only difference is one step counter for all parameters (they are always
stepped together). Parameters that A3C gives no gradient (the bc_head without
``bc_prior``) get a zero gradient and zero moments, hence an update of exactly 0. Its
``state_dict`` is written in the per-parameter layout of ``torch.optim.Adam(model.
parameters())``, so checkpoints stay readable and portable, and ``load_state_dict`` reads it.
The state is created eagerly so that it exists, and is shared, before the workers start;
every worker's ``step_with()`` advances the one common Adam. Unlike ikostrikov/pytorch-a3c and
SAVN, steps take a lock: see :meth:`SharedAdam.step` for the race it prevents. Rollouts and
gradients stay fully asynchronous.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class FlatParameters:
    """A model whose parameters are views of one flat buffer ``data`` (P,), its gradients
    views of one flat buffer ``grad`` (P,) (zeroed with :meth:`zero_grad`, accumulated in
    place by ``backward``), both on the model's device. With ``share=True`` ``data`` is in
    shared memory (a CPU model; no ``grad``: the shared model is never backpropagated)."""

    def __init__(self, model: nn.Module, share: bool = False) -> None:
        self.params = list(model.parameters())
        self.shapes = [tuple(p.shape) for p in self.params]
        self.numels = [p.numel() for p in self.params]
        total = sum(self.numels)
        device = self.params[0].device if self.params else torch.device("cpu")  # a worker's model may sit on a GPU
        self.data = torch.empty(total, dtype=torch.float32, device=device)
        if share:
            self.data.share_memory_()
        self.grad: Tensor | None = None if share else torch.zeros(total, dtype=torch.float32, device=device)
        for p, view in zip(self.params, self.views(self.data), strict=True):
            view.copy_(p.detach())
            p.data = view
        if self.grad is not None:
            for p, view in zip(self.params, self.views(self.grad), strict=True):
                p.grad = view

    def views(self, flat: Tensor) -> list[Tensor]:
        """``flat`` (P,) cut into tensors of the parameters' shapes (views)."""
        return [v.view(s) for v, s in zip(flat.split(self.numels), self.shapes, strict=True)]

    def zero_grad(self) -> None:
        """Zero the gradients in place (never ``set_to_none``: they must stay views)."""
        assert self.grad is not None
        self.grad.zero_()


class SharedAdam(torch.optim.Adam):
    """Adam (default lr 1e-4, the paper's) over a :class:`FlatParameters`' one buffer, with
    shared-memory state. Call :meth:`share_memory` in the main process before starting
    workers. The flat parameter is ``self.flat``; :meth:`step_with` steps it on a gradient."""

    def __init__(self, flat: FlatParameters, lr: float = 1e-4, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, weight_decay: float = 0.0) -> None:
        self.flat = nn.Parameter(flat.data)  # the same storage as the model's parameters
        self.shapes, self.numels = flat.shapes, flat.numels
        super().__init__([self.flat], lr=lr, betas=betas, eps=eps, weight_decay=weight_decay,
                         amsgrad=False, fused=True)
        state = self.state[self.flat]  # Adam's own lazy initialization, done eagerly
        state["step"] = torch.tensor(0.0)
        state["exp_avg"] = torch.zeros_like(self.flat, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(self.flat, memory_format=torch.preserve_format)

    def __getstate__(self) -> dict:  # pickled to the workers: the layout comes along
        return {**super().__getstate__(), "flat": self.flat, "shapes": self.shapes, "numels": self.numels,
                "_lock": getattr(self, "_lock", None)}

    def share_memory(self) -> SharedAdam:
        """Move the state (two moments, step counter) into shared memory, and create the lock
        that serializes steps across processes."""
        import multiprocessing as mp

        for value in self.state[self.flat].values():
            value.share_memory_()
        self._lock = mp.get_context("spawn").Lock()
        return self

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        """One Adam step, under the shared lock when there is one.

        Lock-free (Hogwild) Adam is unsafe with sparse gradients: between one worker's update
        of the first moment and of the second, another worker can step with a first moment
        that includes a gradient its second moment does not yet, and where the second moment
        was ~0 (an embedding row, a category never seen so far) the step is m / eps: weights
        jumped by O(100) within a few dozen 2-worker updates. The step is ~1% of an update.
        """
        lock = getattr(self, "_lock", None)
        if lock is None:
            return super().step(closure)
        with lock:
            return super().step(closure)

    def step_with(self, grad: Tensor) -> None:
        """The gradient hand-off: one step on ``grad`` (P,), a worker's flat local gradient.

        ``grad`` is bound as the shared parameter's ``.grad`` for this step only, then
        unbound: nothing can accumulate into it behind the worker's back (the shared model is
        never backpropagated), and no process holds a second P-sized gradient buffer.
        """
        if grad.shape != self.flat.shape:
            raise ValueError(f"gradient of {grad.numel()} values for {self.flat.numel()} parameters")
        self.flat.grad = grad
        try:
            self.step()
        finally:
            self.flat.grad = None

    def state_dict(self) -> dict:
        """``torch.optim.Adam(model.parameters())``'s layout: one entry per parameter."""
        sd = super().state_dict()
        state = self.state[self.flat]
        per_param = {}
        for i, (m, v) in enumerate(zip(state["exp_avg"].split(self.numels), state["exp_avg_sq"].split(self.numels),
                                       strict=True)):
            per_param[i] = {"step": state["step"].clone(), "exp_avg": m.view(self.shapes[i]).clone(),
                            "exp_avg_sq": v.view(self.shapes[i]).clone()}
        group = {**sd["param_groups"][0], "params": list(range(len(self.numels)))}
        return {"state": per_param, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict) -> None:
        """Load a saved (per-parameter) state for ``--resume``, in place: shared stays shared."""
        groups = state_dict["param_groups"]
        ids = [i for g in groups for i in g["params"]]
        if len(ids) != len(self.numels):
            raise ValueError(f"optimizer state for {len(ids)} parameters, the model has {len(self.numels)}")
        state = self.state[self.flat]
        steps = [0.0]
        for k, (m, v) in enumerate(zip(state["exp_avg"].split(self.numels), state["exp_avg_sq"].split(self.numels),
                                       strict=True)):
            saved = state_dict["state"].get(ids[k])
            if saved is None:  # a parameter the saved run never stepped
                m.zero_()
                v.zero_()
                continue
            m.copy_(saved["exp_avg"].reshape(-1))
            v.copy_(saved["exp_avg_sq"].reshape(-1))
            steps.append(float(saved["step"]))
        state["step"].fill_(max(steps))
        hyper = {k: v for k, v in groups[0].items() if k != "params"}
        self.param_groups[0].update(hyper)

    def num_updates(self) -> int:
        """Updates so far (the step counter)."""
        return int(self.state[self.flat]["step"])
