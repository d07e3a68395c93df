"""Pretraining's validation: action metrics on the val split's expert samples, and the SR of
the behaviour-cloning agent on the val split's fixed episodes."""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from pretrain.losses import action_loss, sample_targets
from toolkit.constants import DONE
from toolkit.models.nav import window_heads

# validation samples are grouped by what the agent can see: Done is the label; the target is
# detected in the current frame (but not yet a goal); it is not detected (search)
STATE_GROUPS = ("done", "target_in_view", "target_out_of_view")


@contextlib.contextmanager
def evaluation_mode(model):
    """``model.eval()`` for the body, its previous mode afterwards."""
    was_training = model.training
    model.eval()
    try:
        yield model
    finally:
        model.train(was_training)


def validate(model, dataset, samples, batch_size: int, loss_kind: str = "expert") -> dict:
    """Validation metrics of ``model`` on ``samples``: ``loss`` (the action loss), ``accuracy``
    (argmax = the expert's action), ``set_accuracy`` (argmax is an optimal action), the set
    accuracy per state group (``STATE_GROUPS``) and, with a goal head, ``goal_accuracy`` and
    ``goal_recall`` (of the goal states)."""
    loss = 0.0
    argmax, in_sets, goal_pred, goal_true = [], [], [], []
    with evaluation_mode(model), torch.inference_mode():
        for i in range(0, len(samples), 4 * batch_size):
            sl = slice(i, i + 4 * batch_size)
            logits, goal = window_heads(model, dataset, samples.windows[sl], samples.targets[sl],
                                        goal=model.config.goal_head)
            labels, optimal, is_goal = sample_targets(dataset, samples, sl)
            loss += float(action_loss(logits, optimal, labels, loss_kind, reduction="sum"))
            logits, goal = logits.cpu(), (None if goal is None else goal.cpu())  # from the device
            pred = logits.argmax(-1)
            argmax.append(pred.numpy())
            in_sets.append(optimal.gather(1, pred[:, None])[:, 0].numpy())
            if goal is not None:
                goal_pred.append((goal > 0).numpy())
                goal_true.append(is_goal.numpy().astype(bool))
    pred, in_set = np.concatenate(argmax), np.concatenate(in_sets)
    states, targets = samples.windows[:, -1], samples.targets
    in_view = dataset.present[states, targets].astype(bool)
    groups = {"done": samples.labels == DONE, "target_in_view": (samples.labels != DONE) & in_view,
              "target_out_of_view": (samples.labels != DONE) & ~in_view}
    out = {"loss": loss / len(samples), "accuracy": float((pred == samples.labels).mean()),
           "set_accuracy": float(in_set.mean())}
    for name, mask in groups.items():
        out[f"set_accuracy_{name}"] = float(in_set[mask].mean()) if mask.any() else None
    if goal_pred:
        is_goal, g = np.concatenate(goal_true), np.concatenate(goal_pred)
        out["goal_accuracy"] = float((g == is_goal).mean())
        out["goal_recall"] = float(g[is_goal].mean()) if is_goal.any() else None
    return out


def validation_sr(model, dataset, acting: str, seed: int) -> dict:
    """SR and SPL of the behaviour-cloning agent on every fixed val episode."""
    from toolkit.agents import BCAgent
    from toolkit.evaluate import evaluate_agent

    with evaluation_mode(model):
        result = evaluate_agent(dataset, "val", BCAgent(model, dataset), runs=1, seed=seed, acting=acting)
    return {"sr": result["overall"]["sr"], "spl": result["overall"]["spl"]}
