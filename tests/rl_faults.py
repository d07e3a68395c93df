"""Fault injection for A3C workers, kept with the tests: a worker entry that runs the real
:func:`rl.worker.worker_main` with a queue that fails on purpose after a few updates.

``toolkit finetune``'s ``finetune(cfg, worker=...)`` takes it as the workers' process
target; a worker process imports this module by name (pytest puts tests/ on sys.path, and
the fork server and spawned children inherit it).
"""

from __future__ import annotations

import functools
import os

from rl.worker import worker_main


class FailingQueue:
    """The workers' queue, until worker ``rank``'s ``after``-th update report: then it raises
    (the worker reports the error and exits 1) or, with ``how="exit"``, the process dies
    without a word (``os._exit(3)``), as a killed one does."""

    def __init__(self, queue, after: int, how: str) -> None:
        self.queue, self.after, self.how, self.updates = queue, after, how, 0

    def put(self, msg) -> None:
        self.queue.put(msg)
        if msg[0] == "rollout":
            self.updates += 1
            if self.updates >= self.after:
                if self.how == "exit":
                    os._exit(3)
                raise RuntimeError(f"injected failure after {self.updates} updates")


def _failing_worker(fail_rank: int, after: int, how: str, rank: int, cfg, model_config, dataset, optimizer,
                    queue, *rest) -> None:
    if rank == fail_rank:
        queue = FailingQueue(queue, after, how)
    worker_main(rank, cfg, model_config, dataset, optimizer, queue, *rest)


def failing_worker(rank: int, after: int, how: str = "raise"):
    """A worker entry in which worker ``rank`` fails after ``after`` updates (picklable)."""
    return functools.partial(_failing_worker, rank, after, how)
