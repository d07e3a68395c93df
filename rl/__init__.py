"""A3C fine-tuning over the offline graph (``toolkit finetune``).

Five small files, as in ikostrikov/pytorch-a3c:

- ``shared_adam.py``: :class:`SharedAdam`, Adam whose moments and step counters live in
  shared memory.
- ``a3c.py``: pure functions: GAE and the actor-critic loss.
- ``worker.py``: one worker process: acting without autograd, the batched rollout recompute,
  the explicit gradient hand-off to the shared model.
- ``train.py``: the ``toolkit finetune`` command: spawns workers, logs, validates, checkpoints.
- ``agent.py``: the greedy agent that ``toolkit evaluate --agent OUT/best.pt`` plays.
"""
