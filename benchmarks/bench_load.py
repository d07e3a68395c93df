"""Loading a dataset: seconds and peak resident memory of ``open_dataset``, per features mode.

Run: python benchmarks/bench_load.py --dataset datasets/build/standard-96.h5 [--splits train val]
    [--modes memory file]

Each mode loads in a fresh interpreter (its peak RSS, ``ru_maxrss``, is that load's alone):
``memory`` holds the backbone maps in RAM, ``file`` reads them from the file on demand
(docs/dataset.md, "Reading large files"). Printed per mode: states, seconds, peak RSS, and
the bytes of the arrays the dataset keeps (what stays resident after the load).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = """
import json, resource, sys, time
import numpy as np
from toolkit.offline.dataset import open_dataset
path, mode, splits = sys.argv[1], sys.argv[2], tuple(sys.argv[3].split(","))
t = time.perf_counter()
ds = open_dataset(path, splits=splits, features=mode)
seconds = time.perf_counter() - t
kept = sum(v.nbytes for v in vars(ds).values() if isinstance(v, np.ndarray))
print(json.dumps({"mode": mode, "states": ds.num_states, "seconds": seconds, "arrays_gib": kept / 2**30,
                  "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--splits", nargs="+", default=["train", "val"])
    parser.add_argument("--modes", nargs="+", default=["memory", "file"], choices=["memory", "file"])
    args = parser.parse_args()
    for mode in args.modes:
        done = subprocess.run([sys.executable, "-c", CHILD, args.dataset, mode, ",".join(args.splits)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"loading {args.dataset} with features={mode} failed: {done.stderr.strip().splitlines()[-1:]}")
        r = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"features={r['mode']}: {r['states']} states ({', '.join(args.splits)}) loaded in {r['seconds']:.1f} s; "
              f"peak RSS {r['peak_rss_gib']:.2f} GiB; arrays kept {r['arrays_gib']:.2f} GiB")


if __name__ == "__main__":
    main()
