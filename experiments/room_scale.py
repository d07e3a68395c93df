"""SR and SPL on `standard`'s test rooms against the number of training rooms.

    python experiments/room_scale.py --datasets datasets/build/standard.h5 \
        datasets/build/standard-96.h5 datasets/build/standard-384.h5 datasets/build/standard-1000.h5

Each dataset is one point of the curve: the `standard` recipe with another training-room
count (the `standard-48` ... `standard-1000` presets; fewer rooms than `standard`'s 24 with
``toolkit build-dataset --preset standard --train-scenes N --reuse datasets/build/standard.h5
--out datasets/build/standard-<4N>.h5``), so every point is scored on the same unseen test
rooms and episodes. Per dataset and model (``--models``: the `toolkit pretrain --model` jobs of
``experiments/paper_tables.py``), the behaviour-cloning agent is trained with the ``cpu``
budget of that script and scored on the test split (3 sampled runs); with ``--finetune`` it
is also fine-tuned with that budget's A3C (the policy alone, as in the main table) and
scored again. Runs live in
``OUT/<dataset stem>/seed<S>/`` with the layout of paper_tables (a rerun skips finished stages
and resumes interrupted ones). ``OUT/room_scale.md``, ``OUT/room_scale.json`` and
``OUT/room_scale.png`` are rewritten after every stage.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from paper_tables import (  # run as a script: experiments/ is on sys.path
    BUDGETS,
    FINETUNE,
    Campaign,
    row_result,
)

from toolkit.errors import CrgnavError, report_errors
from toolkit.io import atomic_path, write_json

MODELS = {"full": "CRG-TSR", "baseline": "Baseline", "detection": "Detection-only MLP"}


def train_rooms(dataset: Path) -> int:
    import h5py

    with h5py.File(dataset, "r") as fh:
        return sum(1 for g in fh["scenes"].values() if g.attrs.get("split") == "train")


def stage_minutes(folder: Path) -> dict[str, float]:
    """Minutes per finished stage name, from the campaign log."""
    log = folder / "campaign.jsonl"
    minutes: dict[str, float] = {}
    if log.exists():
        for line in log.read_text().splitlines():
            row = json.loads(line)
            if "stage" in row and row.get("exit") == 0:
                minutes[row["stage"]] = minutes.get(row["stage"], 0.0) + row["minutes"]
    return minutes


def logged_minutes(run: Path) -> float | None:
    """A training run's own wall time from its log: the sum of the rows' ``seconds``
    (pretraining's epochs), else the span of their ``time`` stamps (fine-tuning's)."""
    log = run / "log.jsonl"
    if not log.exists():
        return None
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    if any("seconds" in r for r in rows):
        return sum(r.get("seconds", 0.0) for r in rows) / 60
    times = [r["time"] for r in rows if "time" in r]
    return (max(times) - min(times)) / 60 if times else None


TRAINING = {"bc": "BC + DAgger", "a3c": "+ A3C"}


def collect(out: Path, datasets: list[Path], models: list[str], seed: int) -> list[dict]:
    """One row per dataset, model and training (behaviour cloning, then A3C where it ran)."""
    rows = []
    for dataset in datasets:
        folder = out / dataset.stem
        minutes = stage_minutes(folder)
        for job in models:
            for kind, training in TRAINING.items():
                agg = row_result(folder, f"{kind}:{job}", [seed])
                if agg is None:
                    continue
                stage = "pretrain" if kind == "bc" else "finetune"
                rows.append({"dataset": str(dataset), "train_rooms": train_rooms(dataset), "model": MODELS[job],
                             "job": job, "training": training,
                             **{k: agg[k] for k in ("sr", "sr_std", "spl", "spl_std", "sr_l5", "spl_l5")},
                             "train_minutes": minutes.get(f"{stage} {job} seed {seed}",
                                                          logged_minutes(folder / f"seed{seed}" / stage / job)),
                             "eval_minutes": minutes.get(f"evaluate {kind}:{job} seed {seed}")})
    return sorted(rows, key=lambda r: (r["job"], r["training"] != TRAINING["bc"], r["train_rooms"]))


def write_report(out: Path, rows: list[dict]) -> None:
    lines = ["| Training rooms | Model | Training | SR (ALL) | SPL (ALL) | SR (L_opt>=5) | SPL (L_opt>=5) | "
             "Training min | Evaluation min |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mins = [f"{r[k]:.1f}" if r[k] is not None else "-" for k in ("train_minutes", "eval_minutes")]
        lines.append(f"| {r['train_rooms']} | {r['model']} | {r['training']} | "
                     f"{100 * r['sr']:.1f} ({100 * r['sr_std']:.1f}) | "
                     f"{r['spl']:.3f} ({r['spl_std']:.3f}) | {100 * r['sr_l5']:.1f} | {r['spl_l5']:.3f} | "
                     f"{mins[0]} | {mins[1]} |")
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "room_scale.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    write_json(out / "room_scale.json", rows)
    if rows:
        plot(rows, out / "room_scale.png")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for (job, name), color in zip(MODELS.items(), ("C0", "C1", "C2"), strict=True):
        for training, style in zip(TRAINING.values(), ("-o", "--*"), strict=True):
            mine = [r for r in rows if r["job"] == job and r["training"] == training]
            if not mine:
                continue
            x = [r["train_rooms"] for r in mine]
            label = name if training == TRAINING["bc"] else f"{name} {training}"
            axes[0].errorbar(x, [100 * r["sr"] for r in mine], yerr=[100 * r["sr_std"] for r in mine],
                             fmt=style, color=color, capsize=3, label=label)
            axes[1].errorbar(x, [r["spl"] for r in mine], yerr=[r["spl_std"] for r in mine], fmt=style,
                             color=color, capsize=3, label=label)
    for ax, label in zip(axes, ("SR (%)", "SPL")):
        ax.set_xscale("log")
        ax.set_xlabel("training rooms")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("standard's test rooms (behaviour cloning + DAgger, then A3C where marked; cpu budget)",
                 fontsize=9)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", type=Path, nargs="+", required=True)
    p.add_argument("--out", type=Path, default=Path("runs/room_scale"))
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", default="cpu", choices=list(BUDGETS))
    p.add_argument("--finetune", action="store_true",
                   help="also fine-tune CRG-TSR and the Baseline with the budget's A3C and score them "
                        "(after their BC agents)")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from finished runs")
    args = p.parse_args(argv)
    return report_errors(f"experiments/{Path(__file__).name}", lambda: run(args),
                         interrupted="interrupted: finished stages are kept; rerun the same command to continue")


def run(args: argparse.Namespace) -> int:
    for dataset in args.datasets:
        if not dataset.exists():
            raise CrgnavError(f"dataset {dataset} not found (toolkit build-dataset --preset {dataset.stem})")
    started = time.perf_counter()
    if not args.report_only:
        for job in args.models:  # model by model, so that an interrupted study leaves whole curves
            for dataset in args.datasets:
                campaign = Campaign(dataset, args.out / dataset.stem, BUDGETS[args.budget], workers=2)
                for kind in ("bc", "a3c") if args.finetune and job in FINETUNE else ("bc",):
                    campaign.evaluate(args.seed, f"{kind}:{job}")
                    write_report(args.out, collect(args.out, args.datasets, args.models, args.seed))
    write_report(args.out, collect(args.out, args.datasets, args.models, args.seed))
    print((args.out / "room_scale.md").read_text())
    print(f"finished in {(time.perf_counter() - started) / 60:.1f} min; {args.out / 'room_scale.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
