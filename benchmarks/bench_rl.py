"""A3C throughput and memory: environment steps/s with 1 and 2 workers, PSS/USS per worker.

Run: python benchmarks/bench_rl.py [--dataset datasets/build/smoke.h5] [--steps 1200]
    [--envs-per-worker 4] [--workers 1,2] [--precision auto] [--act-precision fp32]
    [--extractor-chunk 20] [--device cpu]
Without --dataset (and without datasets/build/smoke.h5) a synthetic dataset with the smoke
preset's dimensions (512 x 2 x 2 features, appearance 256) is written to a temporary folder.
The workers are the real ones (:func:`rl.worker.worker_main`: batched acting over E envs,
the update of :func:`rl.update.update`, shared Adam) with the full CRG-TSR model, started the
way ``toolkit finetune`` starts them (:func:`rl.worker.worker_context`); a step is one
environment step, learning included. Timing starts once every worker has reported its first
update (start-up excluded). Each setting runs twice: timed without memory sampling, then
again while /proc/PID/smaps_rollup is read every ``--sample-every`` s (50 ms) as the
workers run, and the largest value of each process is reported: Pss (shared pages split
between the processes that map them) and USS (private pages). "all processes" sums the
main process, the fork server (when used) and the workers in two ways: the sum of each
process's own peak (an upper bound: as if every worker hit its update's peak at the same
moment) and the peak of the sum (all processes read in the same sample). The growth per
extra worker is the difference of each between the largest and the smallest worker count.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue as queue_module
import tempfile
import threading
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def smaps(pid: int) -> dict[str, float]:
    """Rss, Pss and USS (Private_Clean + Private_Dirty) of a process, in MB."""
    out = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        key, value = line.split(":", 1)
        out[key] = int(value.split()[0]) / 1024
    return {"rss": out["Rss"], "pss": out["Pss"], "uss": out["Private_Clean"] + out["Private_Dirty"]}


def _forkserver_pid() -> int | None:
    from multiprocessing import forkserver

    return getattr(forkserver._forkserver, "_forkserver_pid", None)


def measure(dataset, workers: int, steps: int, num_steps: int, envs: int, precision: str,
            act_precision: str, chunk: int, sample_every: float | None, device: str = "cpu") -> dict:
    """One run of ``workers`` workers; memory sampled every ``sample_every`` s (None: not at
    all, so that the sampling, whose page-table walks take CPU from the workers, cannot slow
    the timed run); ``device``: where the workers' local models compute (``--device``)."""
    from rl.config import FinetuneConfig
    from rl.shared_adam import FlatParameters, SharedAdam
    from rl.worker import Progress, worker_context, worker_main
    from toolkit.models import ModelConfig, build_model

    model_cfg = ModelConfig.for_dataset(dataset)  # the full CRG-TSR
    shared = build_model(model_cfg, seed=0)
    optimizer = SharedAdam(FlatParameters(shared, share=True)).share_memory()
    cfg = FinetuneConfig(dataset=str(dataset.path), workers=workers, num_steps=num_steps, envs_per_worker=envs,
                         precision=precision, act_precision=act_precision, extractor_chunk=chunk)
    ctx = worker_context()
    q, stop = ctx.Queue(), ctx.Event()
    progress = Progress(ctx)
    procs = [ctx.Process(target=worker_main, daemon=True,
                         args=(r, cfg, model_cfg, dataset, optimizer, q, stop, progress, (None, None), 1000 + r),
                         kwargs={"device": device}) for r in range(workers)]
    for p in procs:
        p.start()
    started: set[int] = set()
    t0 = None
    counted = 0
    memory: dict[str, dict] = {}
    peak_total = 0.0  # the largest total PSS of one sample (all processes read together)
    done = threading.Event()

    def sample() -> None:
        nonlocal peak_total
        pids = {f"worker{r}": p.pid for r, p in enumerate(procs)} | {"main": os.getpid()}
        if _forkserver_pid() is not None:
            pids["forkserver"] = _forkserver_pid()
        total = 0.0
        for name, pid in pids.items():
            with contextlib.suppress(OSError):
                m = smaps(pid)
                total += m["pss"]
                old = memory.get(name)
                memory[name] = m if old is None else {k: max(old[k], m[k]) for k in m}
        peak_total = max(peak_total, total)

    def sampler() -> None:
        # its own thread, on a clock: sampling when a worker reports (after its update, once
        # its memory is trimmed) would miss the updates' peaks
        while not done.wait(sample_every):
            sample()

    thread = threading.Thread(target=sampler, daemon=True)  # started with the timing
    try:
        while True:
            try:
                msg = q.get(timeout=120)
            except queue_module.Empty:
                raise RuntimeError("no report from the workers for 120 s") from None
            if msg[0] == "error":
                raise RuntimeError(f"worker {msg[1]} died: {msg[2]}")
            if msg[0] != "rollout":
                continue
            if t0 is None:
                started.add(msg[1])
                if len(started) == workers:
                    t0 = time.perf_counter()
                    if sample_every is not None:
                        thread.start()
                continue
            counted += msg[2]["steps"]
            if counted >= steps:
                break
        elapsed = time.perf_counter() - t0
    finally:
        done.set()
        if thread.is_alive():
            thread.join()
        stop.set()
        deadline = time.monotonic() + 30
        while any(p.is_alive() for p in procs) and time.monotonic() < deadline:
            with contextlib.suppress(queue_module.Empty):
                q.get(timeout=0.1)
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
    if sample_every is None:
        return {"workers": workers, "steps": counted, "seconds": elapsed, "steps_per_s": counted / elapsed,
                "start_method": ctx.get_start_method()}
    worker_mem = [memory[f"worker{r}"] for r in range(workers)]
    return {"workers": workers, "steps": counted, "seconds": elapsed, "steps_per_s": counted / elapsed,
            "worker_mem": worker_mem, "main_mem": memory["main"], "server_mem": memory.get("forkserver"),
            "total_pss": sum(m["pss"] for m in memory.values()), "peak_total_pss": peak_total,
            "start_method": ctx.get_start_method()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=None, help="dataset file (default: smoke if built, else synthetic)")
    parser.add_argument("--steps", type=int, default=1200, help="timed environment steps per setting")
    parser.add_argument("--num-steps", type=int, default=20, help="rollout length")
    parser.add_argument("--envs-per-worker", type=int, default=None, help="default: toolkit finetune's")
    parser.add_argument("--precision", default=None, help="recompute precision (default: toolkit finetune's)")
    parser.add_argument("--act-precision", default=None, help="acting precision (default: toolkit finetune's)")
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    parser.add_argument("--sample-every", type=float, default=0.05,
                        help="seconds between memory samples in the memory runs (an update takes ~0.6 s)")
    parser.add_argument("--extractor-chunk", type=int, default=None,
                        help="windows per chunk of the extractor backward (default: toolkit finetune's)")
    parser.add_argument("--device", default="cpu", help="the workers' learner device: cpu, cuda or cuda:N "
                        "(toolkit finetune --device)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from toolkit.device import resolve_device

    device = str(resolve_device(args.device))
    from toolkit.offline.dataset import open_dataset

    path = args.dataset
    if path is None and (REPO / "datasets/build/smoke.h5").exists():
        path = str(REPO / "datasets/build/smoke.h5")
    if path is None:
        from toolkit.testing import write_synthetic_dataset

        path = str(write_synthetic_dataset(Path(tempfile.mkdtemp()) / "synthetic_smoke_dims.h5",
                                           feature_shape=(512, 2, 2), appearance_dim=256))
    from rl.config import FinetuneConfig

    defaults = FinetuneConfig()
    envs = args.envs_per_worker or defaults.envs_per_worker
    precision = args.precision or defaults.precision
    act_precision = args.act_precision or defaults.act_precision
    chunk = args.extractor_chunk or defaults.extractor_chunk
    dataset = open_dataset(path, splits=("train",)).share_memory()
    cores = os.cpu_count() or 1
    print(f"dataset {path}: features {dataset.feature_shape}, appearance {dataset.appearance_dim}, "
          f"{dataset.num_states} states; {cores} cores; {envs} envs per worker, num_steps {args.num_steps}, "
          f"recompute precision {precision}, acting precision {act_precision}, extractor chunk {chunk}, "
          f"device {device}")
    results = []
    for n in args.workers.split(","):  # a timed run, then a memory run of the same setting
        timed = measure(dataset, int(n), args.steps, args.num_steps, envs, precision, act_precision, chunk, None,
                        device)
        r = measure(dataset, int(n), args.steps, args.num_steps, envs, precision, act_precision, chunk,
                    args.sample_every, device)
        results.append(r | {k: timed[k] for k in ("steps", "seconds", "steps_per_s")})
    print(f"speed: runs without memory sampling; memory: second runs, sampled every {args.sample_every} s")
    for r in results:
        mem = ", ".join(f"pss {m['pss']:.0f} / uss {m['uss']:.0f} / rss {m['rss']:.0f}" for m in r["worker_mem"])
        server = "" if r["server_mem"] is None else f"; fork server pss {r['server_mem']['pss']:.0f}"
        used = min(r["workers"], cores)
        print(f"{r['workers']} worker(s) ({r['start_method']}): {r['steps_per_s']:.1f} env steps/s total, "
              f"{r['steps_per_s'] / used:.1f} per core ({r['steps']} steps in {r['seconds']:.1f} s); "
              f"worker MB (peak): {mem}; main pss {r['main_mem']['pss']:.0f}{server}; "
              f"all processes pss {r['total_pss']:.0f} (sum of peaks), {r['peak_total_pss']:.0f} (peak of the sum)")
    if len(results) >= 2:
        a, b = results[0], results[-1]
        n = max(b["workers"] - a["workers"], 1)
        extra = (b["total_pss"] - a["total_pss"]) / n
        together = (b["peak_total_pss"] - a["peak_total_pss"]) / n
        print(f"memory per extra worker (growth of the total PSS): {extra:.0f} MB from the sum of each "
              f"process's peak (as if every worker peaked at once), {together:.0f} MB from the peak of "
              f"the total")


if __name__ == "__main__":
    main()
