"""Fault injection: kill a build, a pretraining, an import and an export at random points,
resume or rerun, and compare the result with an uninterrupted run.

    python benchmarks/fault_injection.py --reps 20 [--seed 0] [--work DIR] [--stages build,import,export,pretrain]

Each repetition kills each stage's command (SIGKILL or SIGINT, at a random time: up to 0.9
times the uninterrupted run's time for the build and the pretraining, which resume, and 1.5
times for the import and the export, which repeat their unfinished work) until a rerun of
the same command finishes:
- ``toolkit build-dataset``: the resumed dataset must hold exactly the reference's datasets
  and attributes;
- ``toolkit import-ai2thor`` of the reference's export: the same, against an uninterrupted
  import;
- ``toolkit export-ai2thor`` of the reference over an earlier export of another dataset:
  after every kill the folder holds one whole export (the earlier one, the new one, or the
  earlier one renamed aside mid-swap), and the finished folder equals an uninterrupted
  export file by file, byte by byte;
- ``toolkit pretrain`` (resumed with ``--resume`` once a ``last.pt`` exists): its ``last.pt``
  and ``best.pt`` weights must equal the reference's.
A repetition is clean when all of that holds and no ``.parts``, lock, temporary or staging
folder is left next to any output. The recipe is tiny (one bathroom per split, 32 px) so a
repetition takes about a minute on two cores; the exit status is the number of unclean
repetitions (0: all clean).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RECIPE = {"description": "fault injection: one bathroom per split", "train_scenes": 1, "val_scenes": 1,
          "test_scenes": 0, "image_size": 32, "size_scale": 0.5, "episodes_per_scene": 6,
          "room_types": ["bathroom"]}
PRETRAIN = ["--seq-len", "2", "--layers", "1", "--heads", "2", "--batch-size", "16", "--threads", "1",
            "--episodes", "40", "--val-episodes", "6", "--epochs", "2", "--dagger", "1",
            "--dagger-episodes", "10", "--precision", "fp32", "--no-progress"]


def toolkit(*args: str) -> list[str]:
    return [sys.executable, "-m", "toolkit", *args]


def run_killed(cmd: list[str], rng: random.Random, max_delay: float) -> tuple[int, str]:
    """Start ``cmd``; kill it after a random delay unless it finished; (exit status, how)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    delay = rng.uniform(0.5, max_delay)
    try:
        return proc.wait(timeout=delay), "finished"
    except subprocess.TimeoutExpired:
        sig = rng.choice([signal.SIGKILL, signal.SIGINT])
        os.killpg(proc.pid, sig)  # the whole group: build workers die with their parent
        proc.wait()
        return proc.returncode, f"{sig.name} at {delay:.1f}s"


def until_done(cmd_first: list[str], cmd_resume, rng: random.Random, max_delay: float, log: list) -> None:
    cmd = cmd_first
    for _ in range(100):
        code, how = run_killed(cmd, rng, max_delay)
        log.append(how)
        if how == "finished":
            if code != 0:
                raise RuntimeError(f"{' '.join(cmd[2:])} exited {code} after {log}")
            return
        cmd = cmd_resume()
    raise RuntimeError("did not finish in 100 tries")


def contents(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as fh:
        out["@file"] = {k: str(v) for k, v in fh.attrs.items() if k != "crgnav_version"}

        def visit(name, obj):
            out[name] = obj[()] if isinstance(obj, h5py.Dataset) else {k: str(v) for k, v in obj.attrs.items()}

        fh.visititems(visit)
    return out


def same_contents(a: Path, b: Path) -> list[str]:
    ca, cb = contents(a), contents(b)
    problems = [f"only in one file: {k}" for k in sorted(ca.keys() ^ cb.keys())]
    for key in sorted(ca.keys() & cb.keys()):
        x, y = ca[key], cb[key]
        same = np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
        if not same:
            problems.append(f"differs: {key}")
    return problems


def same_weights(a: Path, b: Path) -> list[str]:
    import torch

    sa = torch.load(a, weights_only=True)["model_state"]
    sb = torch.load(b, weights_only=True)["model_state"]
    if sa.keys() != sb.keys():
        return [f"{a.name}: different tensors"]
    return [f"{a.name}: {k} differs" for k in sa if not torch.equal(sa[k], sb[k])]


def leftovers(out: Path) -> list[str]:
    names = [out.name + ".parts", out.name + ".lock"]
    found = [n for n in names if (out.parent / n).exists()]
    return found + [p.name for p in out.parent.glob(f".{out.name}.*")]


def folder_files(root: Path) -> dict[str, bytes]:
    """Every file of an export folder; ``crgnav.json`` without the folder's own path (its
    ``export_config.out``), so exports of one dataset to two folders compare equal."""
    files = {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}
    if "crgnav.json" in files:
        info = json.loads(files["crgnav.json"])
        info.get("export_config", {}).pop("out", None)
        files["crgnav.json"] = json.dumps(info, sort_keys=True).encode()
    return files


def export_state(out: Path, earlier: dict, new: dict) -> str:
    """Which whole export ``out`` holds after a kill: "earlier", "new", "earlier, mid-swap"
    (renamed aside between the swap's two renames), or what is wrong."""
    if out.is_dir():
        files = folder_files(out)
        return "earlier" if files == earlier else "new" if files == new else "BROKEN: neither export"
    aside = out.with_name(f".{out.name}.export-old")
    if aside.is_dir() and folder_files(aside) == earlier:
        return "earlier, mid-swap"
    return "BROKEN: no export"


def until_done_checked(cmd: list[str], rng: random.Random, max_delay: float, log: list, check) -> list[str]:
    """``until_done`` with ``check()`` after every kill; returns the problems it found."""
    problems = []
    for _ in range(100):
        code, how = run_killed(cmd, rng, max_delay)
        if how == "finished":
            log.append(how)
            if code != 0:
                raise RuntimeError(f"{' '.join(cmd[2:])} exited {code} after {log}")
            return problems
        state = check()
        log.append(f"{how} ({state})")
        if state.startswith("BROKEN"):
            problems.append(f"after {how}: {state}")
    raise RuntimeError("did not finish in 100 tries")


STAGES = ("build", "import", "export", "pretrain")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated, of {', '.join(STAGES)}")
    args = parser.parse_args()
    stages = args.stages.split(",")
    if not set(stages) <= set(STAGES):
        parser.error(f"--stages: choose from {', '.join(STAGES)}")
    work = args.work or Path(tempfile.mkdtemp(prefix="crgnav-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    recipe = work / "faults.json"
    recipe.write_text(json.dumps(RECIPE))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def timed(cmd: list[str]) -> float:
        t = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t

    ref = work / "ref.h5"
    seconds = {"build": timed(toolkit("build-dataset", "--preset", str(recipe), "--out", str(ref), "--workers", "1",
                                      "--force", "--no-progress"))}
    ref_thor, ref_import, ref_run = work / "ref_thor", work / "ref_import.h5", work / "ref_run"
    other = work / "other.h5"  # the earlier export's dataset: another recipe's rooms
    if "export" in stages or "import" in stages:
        subprocess.run([sys.executable, "-c", "import sys; from toolkit.testing import write_synthetic_dataset; "
                        "write_synthetic_dataset(sys.argv[1])", str(other)], env=env, check=True)
        shutil.rmtree(ref_thor, ignore_errors=True)  # timed over an earlier export, as the repetitions run it
        subprocess.run(toolkit("export-ai2thor", str(other), "--out", str(ref_thor), "--no-progress"), env=env,
                       check=True, stdout=subprocess.DEVNULL)
        seconds["export"] = timed(toolkit("export-ai2thor", str(ref), "--out", str(ref_thor), "--no-progress"))
        seconds["import"] = timed(toolkit("import-ai2thor", str(ref_thor), "--out", str(ref_import), "--force",
                                          "--no-progress"))
    if "pretrain" in stages:
        seconds["pretrain"] = timed(toolkit("pretrain", "--dataset", str(ref), "--out", str(ref_run), "--force",
                                            *PRETRAIN))
    print("reference: " + ", ".join(f"{k} {v:.1f}s" for k, v in seconds.items())
          + " (kills fall in 0.5 s .. these x 0.9 for build and pretrain, x 1.5 for import and export, + 1 s)",
          flush=True)
    new_export = folder_files(ref_thor) if "export" in stages else {}

    rng = random.Random(args.seed)
    unclean = 0
    for rep in range(args.reps):
        t = time.perf_counter()
        logs: dict[str, list[str]] = {}
        problems: list[str] = []
        if "build" in stages:
            out = work / f"rep{rep}.h5"
            build = toolkit("build-dataset", "--preset", str(recipe), "--out", str(out), "--workers", "1",
                            "--no-progress")
            until_done(build, lambda build=build: build, rng, 0.9 * seconds["build"] + 1, logs.setdefault("build", []))
            problems += same_contents(ref, out) + [f"build left behind: {n}" for n in leftovers(out)]
        if "import" in stages:
            out = work / f"rep{rep}_import.h5"
            cmd = toolkit("import-ai2thor", str(ref_thor), "--out", str(out), "--no-progress")
            until_done(cmd, lambda cmd=cmd: cmd, rng, 1.5 * seconds["import"] + 1, logs.setdefault("import", []))
            problems += same_contents(ref_import, out) + [f"import left behind: {n}" for n in leftovers(out)]
        if "export" in stages:
            out = work / f"rep{rep}_thor"
            subprocess.run(toolkit("export-ai2thor", str(other), "--out", str(out), "--no-progress"), env=env,
                           check=True, stdout=subprocess.DEVNULL)
            earlier = folder_files(out)
            cmd = toolkit("export-ai2thor", str(ref), "--out", str(out), "--no-progress")
            problems += until_done_checked(cmd, rng, 1.5 * seconds["export"] + 1, logs.setdefault("export", []),
                                           lambda out=out, earlier=earlier: export_state(out, earlier, new_export))
            if folder_files(out) != new_export:
                problems.append("the export differs from the uninterrupted one")
            problems += [f"export left behind: {n}" for n in leftovers(out)]
        if "pretrain" in stages:
            run = work / f"rep{rep}_run"
            first = toolkit("pretrain", "--dataset", str(ref), "--out", str(run), *PRETRAIN)

            def resume(run=run, first=first):
                return first + ["--resume"] if (run / "last.pt").exists() else first

            until_done(first, resume, rng, 0.9 * seconds["pretrain"] + 1, logs.setdefault("pretrain", []))
            for name in ("last.pt", "best.pt"):
                problems += same_weights(ref_run / name, run / name)
            problems += [f"pretrain left behind: {n}" for n in leftovers(run)]
        unclean += bool(problems)
        status = "clean" if not problems else "UNCLEAN: " + "; ".join(problems[:5])
        print(f"rep {rep}: " + ", ".join(f"{k} [{', '.join(v)}]" for k, v in logs.items())
              + f" -> {status} ({time.perf_counter() - t:.0f}s)", flush=True)
    print(f"{args.reps - unclean} of {args.reps} repetitions clean (work folder {work})")
    return unclean


if __name__ == "__main__":
    sys.exit(main())
