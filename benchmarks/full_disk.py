"""Full disk: write one scene's part file under every file-size limit of a range and check that
each write ends in one ``OSError`` (EFBIG) and leaves nothing behind, never in a crash.

    python benchmarks/full_disk.py [--start 1000] [--stop 300000] [--step 7]

The room is the full-disk test's bathroom (32 px), rendered once; each limit is a
``RLIMIT_FSIZE`` of the writing process, the stand-in for a disk that fills at that byte. HDF5
is told a failed write was done and goes on, reading back what it wrote: answered with zeros
there, it crashes, at rare limits that depend on the bytes written (the recipe's path among
them: one limit in 2,000 around 40,000 for one path), hence a fine step. The sweep runs in a child process
so that a crash is reported with its limit; the exit status is the number of limits that did
not end in EFBIG (0: all clean). About 65 ms a limit on 2 cores.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# tests/test_reliability.py's full-disk build: one bathroom, 32 px
RECIPE = {"train_scenes": 1, "val_scenes": 0, "test_scenes": 0, "image_size": 32, "size_scale": 0.5,
          "episodes_per_scene": 4, "room_types": ["bathroom"]}


def sweep(limits: range, work: Path) -> None:
    """In this process: render the room, write its part under each limit, print each outcome."""
    from toolkit.offline import build, writer
    from toolkit.offline.presets import load_preset

    recipe = work / "recipe.json"
    recipe.write_text(json.dumps(RECIPE))
    source = build.BuildSource(load_preset(str(recipe)))
    data = source.scene(source.scene_ids()[0])
    part, fingerprint = work / "part.h5", source.recipe_fingerprint()
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead of killing
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    for limit in limits:
        print("start", limit, flush=True)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
        try:
            writer.write_part(part, data, fingerprint)
            outcome = "written"
        except OSError as exc:
            outcome = "efbig" if exc.errno == errno.EFBIG else f"errno {exc.errno}"
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
        left = sorted(p.name for p in work.iterdir() if p.name != recipe.name and p.name != part.name)
        if outcome == "written":
            part.unlink()
        print(outcome if not left else f"left {left}", limit, flush=True)
        for name in left:
            (work / name).unlink()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--start", type=int, default=1000)
    parser.add_argument("--stop", type=int, default=300_000)
    parser.add_argument("--step", type=int, default=7)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    limits = range(args.start, args.stop, args.step)
    with tempfile.TemporaryDirectory() as tmp:
        if args.child:
            sweep(limits, Path(tmp))
            return 0
        bad, start = [], args.start
        while start < args.stop:  # a crash ends the child: go on after its limit
            env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
            cmd = [sys.executable, __file__, "--child", "--start", str(start), "--stop", str(args.stop),
                   "--step", str(args.step)]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            lines = [line.split() for line in done.stdout.splitlines()]
            bad += [(" ".join(w[:-1]), int(w[-1])) for w in lines if w[0] not in ("start", "efbig", "written")]
            if done.returncode == 0:
                break
            crashed = int(lines[-1][-1]) if lines else start
            bad.append((f"exit {done.returncode}", crashed))
            start = crashed + args.step
    for outcome, limit in bad:
        print(f"limit {limit}: {outcome}")
    print(f"{len(limits)} limits from {args.start} to {args.stop} step {args.step}: {len(bad)} not clean")
    return len(bad)


if __name__ == "__main__":
    sys.exit(main())
