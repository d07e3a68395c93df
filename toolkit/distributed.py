"""Several processes, one run: torch.distributed set up from torchrun's environment.

    torchrun --nproc_per_node 4 -m toolkit pretrain --dataset F --out DIR
    torchrun --nnodes 2 --nproc_per_node 4 --rdzv_backend c10d --rdzv_endpoint HOST:29500 \\
        -m toolkit pretrain --dataset F --out DIR          # the same command on every node

torchrun starts the processes and sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR`` and ``MASTER_PORT`` in each; :func:`init` reads them and joins the process
group: ``nccl`` when the ranks compute on CUDA (rank r on ``cuda:LOCAL_RANK``), ``gloo`` on
the CPU. Without those variables (a plain ``toolkit pretrain``) nothing is initialised and
the :class:`Context` is the one process, rank 0 of 1. Rank 0 alone writes files and prints;
every rank reads the same dataset and, on ``--resume``, the same ``last.pt``, so every node
needs the output folder on a shared file system.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from toolkit.errors import CrgnavError

if TYPE_CHECKING:
    import torch

COLLECTIVE_TIMEOUT_MIN = 60  # how long a rank waits for the others at a collective
RENDEZVOUS_TIMEOUT_S = 300  # how long a rank waits for the others to start
RENDEZVOUS_TIMEOUT_ENV = "CRGNAV_RENDEZVOUS_TIMEOUT"


@dataclass(frozen=True)
class Context:
    """This process's place in the run and the device it computes on."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None  # None: a single process, no process group

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs and results."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def print(self, *args: Any, **kwargs: Any) -> None:
        """``print`` on rank 0 only; in a multi-rank run prefixed with ``[rank 0/N]``."""
        if not self.is_main:
            return
        if self.distributed:
            args = (f"[rank {self.rank}/{self.world_size}]", *args)
        print(*args, **kwargs)

    def shard(self, n: int) -> slice:
        """The positions of ``n`` items this rank takes: every ``world_size``-th from ``rank``
        (a batch's rows split as evenly as they go, the first ranks one more)."""
        return slice(self.rank, n, self.world_size)


def launched_by_torchrun() -> bool:
    """Whether this process was started by torchrun (or with its variables set by hand)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def torchrun_ranks() -> tuple[int, int, int]:
    """(RANK, WORLD_SIZE, LOCAL_RANK) from torchrun's variables, checked: integers,
    0 <= RANK < WORLD_SIZE, and MASTER_ADDR / MASTER_PORT present; else one CrgnavError
    naming the variable (a rank outside the world would wait for peers that never come)."""
    def number(name: str, default: str | None = None) -> int:
        text = os.environ.get(name, default)
        if text is None:
            raise CrgnavError(f"torchrun variable {name} is not set (RANK and WORLD_SIZE are: "
                              "start the run with torchrun, or unset them for one process)")
        try:
            return int(text)
        except ValueError:
            raise CrgnavError(f"torchrun variable {name}={text!r} is not an integer") from None

    rank, world, local = number("RANK"), number("WORLD_SIZE"), number("LOCAL_RANK", "0")
    if world < 1 or not 0 <= rank < world:
        raise CrgnavError(f"torchrun variables RANK={rank}, WORLD_SIZE={world}: need 0 <= RANK < WORLD_SIZE")
    if local < 0:
        raise CrgnavError(f"torchrun variable LOCAL_RANK={local} is negative")
    if not os.environ.get("MASTER_ADDR"):
        raise CrgnavError("torchrun variable MASTER_ADDR is not set (RANK and WORLD_SIZE are)")
    port = number("MASTER_PORT")
    if not 0 < port < 65536:
        raise CrgnavError(f"torchrun variable MASTER_PORT={port} is not a port")
    return rank, world, local


def _rendezvous(rank: int, world: int):
    """The run's TCPStore (torchrun's agent store, or rank 0's), once every rank has checked
    in: a rank that does not come within :func:`rendezvous_timeout` is one CrgnavError
    naming the missing ranks, instead of a wait of the collective timeout (an hour)."""
    import torch.distributed as dist

    host, port = os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"])
    wait = datetime.timedelta(seconds=rendezvous_timeout())
    agent_store = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"  # torchrun hosts it
    try:
        store = dist.TCPStore(host, port, world, is_master=rank == 0 and not agent_store, timeout=wait,
                              wait_for_workers=False)
    except (RuntimeError, ValueError, OSError) as exc:
        raise CrgnavError(f"rank {rank}/{world}: no rendezvous store at {host}:{port} within "
                          f"{wait.total_seconds():g} s ({' '.join(str(exc).split())[:160]})") from None
    joined = dist.PrefixStore(f"crgnav/{os.environ.get('TORCHELASTIC_RESTART_COUNT', '0')}/joined", store)
    joined.set(str(rank), "1")
    try:
        joined.wait([str(r) for r in range(world)], wait)
    except (RuntimeError, ValueError, OSError):
        missing = [r for r in range(world) if not joined.check([str(r)])]
        raise CrgnavError(f"rank {rank}/{world}: ranks {', '.join(map(str, missing))} did not join within "
                          f"{wait.total_seconds():g} s (start every rank, e.g. with torchrun; "
                          f"{RENDEZVOUS_TIMEOUT_ENV} sets the wait)") from None
    return store


def rendezvous_timeout() -> float:
    """Seconds a rank waits for the others to join (``CRGNAV_RENDEZVOUS_TIMEOUT``, default
    :data:`RENDEZVOUS_TIMEOUT_S`)."""
    text = os.environ.get(RENDEZVOUS_TIMEOUT_ENV, str(RENDEZVOUS_TIMEOUT_S))
    try:
        value = float(text)
    except ValueError:
        raise CrgnavError(f"{RENDEZVOUS_TIMEOUT_ENV}={text!r} is not a number of seconds") from None
    if not 0 < value < float("inf"):
        raise CrgnavError(f"{RENDEZVOUS_TIMEOUT_ENV}={text!r} must be a positive number of seconds")
    return value


def init(device_spec: str = "auto") -> Context:
    """Join the run's process group (under torchrun) and resolve this rank's device.

    ``device_spec`` is the stage's ``--device``; under torchrun ``cuda`` (and ``auto`` with
    GPUs) means ``cuda:LOCAL_RANK``, one GPU per rank. A second call returns the same group.
    """
    import torch
    import torch.distributed as dist

    from toolkit.device import resolve_device

    if not launched_by_torchrun():
        return Context(0, 1, 0, resolve_device(device_spec), None)
    rank, world, local = torchrun_ranks()
    device = resolve_device(device_spec)
    if device.type == "cuda":
        if str(device_spec).strip().lower() in ("auto", "cuda"):
            device = resolve_device(f"cuda:{local}")
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        store = _rendezvous(rank, world)
        try:
            # the other ranks wait while rank 0 validates or rolls out DAgger's episodes alone
            dist.init_process_group(backend, store=store, rank=rank, world_size=world,
                                    timeout=datetime.timedelta(minutes=COLLECTIVE_TIMEOUT_MIN),
                                    device_id=device if device.type == "cuda" else None)
        except (RuntimeError, ValueError, OSError) as exc:
            raise CrgnavError(f"rank {rank}/{world}: cannot join the process group ({backend}): "
                              f"{' '.join(str(exc).split())[:200]}") from None
    return Context(rank, world, local, device, backend)


def shutdown(ctx: Context) -> None:
    """Leave the process group (a no-op for a single process)."""
    import torch.distributed as dist

    if ctx.backend is not None and dist.is_initialized():
        dist.destroy_process_group()


def broadcast(ctx: Context, obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank (picklable; a single process returns it)."""
    if not ctx.distributed:
        return obj
    import torch.distributed as dist

    box = [obj if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0, device=ctx.device if ctx.backend == "nccl" else None)
    return box[0]


def all_reduce_(ctx: Context, tensors: list[torch.Tensor], op: str = "mean") -> None:
    """Sum (``op="sum"``) or average (``"mean"``) ``tensors`` in place over the ranks, as one
    flat all-reduce; a single process leaves them as they are."""
    if not ctx.distributed:
        return
    import torch
    import torch.distributed as dist

    flat = torch.cat([t.reshape(-1) for t in tensors])
    dist.all_reduce(flat)
    if op == "mean":
        flat /= ctx.world_size
    offset = 0
    for t in tensors:
        t.copy_(flat[offset : offset + t.numel()].view_as(t))
        offset += t.numel()


def barrier(ctx: Context) -> None:
    if ctx.distributed:
        import torch.distributed as dist

        dist.barrier()
