"""Detector quality as a dial: SR of trained models on one room recipe's test episodes, with
node rows from perceptions of decreasing quality.

    python experiments/perception_dial.py \
        --datasets datasets/build/standard.h5 datasets/build/standard-noisy-low.h5 \
                   datasets/build/standard-noisy-high.h5 datasets/build/standard-learned.h5 \
        --agent CRG-TSR=runs/experiments/seed0/finetune/full/best.pt \
        --agent Baseline=runs/experiments/seed0/finetune/baseline/best.pt \
        --agent "Detection-only MLP=runs/experiments/seed0/pretrain/detection/best.pt" \
        --matched "CRG-TSR trained on each=A.pt,B.pt,C.pt,D.pt"

``--datasets`` (each ``PATH`` or ``LABEL=PATH``, in the order the figure draws them): builds of
one recipe that differ only in perception (oracle, noisy at two levels, learned: e.g.
``toolkit build-dataset --preset standard --perception noisy --noise 0.1,0.05,0.1 --out ...``),
so every dataset has the same test rooms and episodes; anything else is refused in one line.
``--agent LABEL=CKPT`` is scored on every dataset (``toolkit evaluate --perception-shift``:
a model trained on oracle rows, scored on noisy or learned ones); ``--matched
LABEL=CKPT,CKPT,...`` names one checkpoint per dataset, each scored on its own dataset only
(agents trained on each level: one line of the figure).

Each cell is ``toolkit evaluate --split test --runs R --json OUT/cells/<dataset>/<agent>.json``;
a rerun skips the cells that exist (after checking each was scored for the same checkpoint
and dataset) and scores the rest. After every cell ``OUT/perception_dial.md`` (SR with its
95 % interval and SPL per agent and dataset), ``OUT/perception_dial.json`` and
``OUT/perception_dial.png`` (SR against detector quality, one line per agent, at print
size) are rewritten from the cells that exist; the report also gives each agent's SR change
against the first dataset, paired on the same episodes, with its interval and p-value.

Detector quality is measured the same way for every perception, on the split's states: the
node rows' recall (a category with a visible instance has a row) and precision (a row's
category has a visible instance), against the renderer's ground truth (``visibility/pixels``).
Oracle rows score 1 and 1; box, depth and confidence errors do not enter these two numbers.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toolkit.errors import CrgnavError, report_errors
from toolkit.io import atomic_path, write_json
from toolkit.offline.presets import NOISE_FIELDS, PERCEPTION_FIELDS

# recipe fields that may differ between the dial's datasets: their perception and its noise
# (and the preset's name, which does not decide the content)
PERCEPTION_KEYS = ("preset", *PERCEPTION_FIELDS, *NOISE_FIELDS)
NOISE_NAMES = {"miss_prob": "miss", "box_jitter": "jitter", "false_positive_rate": "FP",
               "depth_noise": "depth", "small_miss_prob": "small miss"}


@dataclass
class Point:
    """One dataset of the dial: where it is, its label and perception, its detector quality."""

    path: Path
    label: str
    perception: dict
    quality: dict
    fingerprint: str

    @property
    def key(self) -> str:
        return slug(self.label)


@dataclass
class Agent:
    """One line of the figure: a checkpoint per dataset index it is scored on."""

    label: str
    checkpoints: dict[int, Path] = field(default_factory=dict)
    matched: bool = False  # one checkpoint per dataset, each scored on its own

    @property
    def key(self) -> str:
        return slug(self.label)


def slug(label: str) -> str:
    """A file name of a label: letters, digits, dots and dashes."""
    return re.sub(r"[^A-Za-z0-9.]+", "-", label).strip("-").lower() or "unnamed"


def split_label(text: str) -> tuple[str | None, str]:
    """``LABEL=VALUE`` as (LABEL, VALUE); a text without ``=`` as (None, text)."""
    label, sep, value = text.partition("=")
    return (label.strip(), value) if sep and label.strip() else (None, text)


# ---------------------------------------------------------------------- the datasets
def perception_label(record: dict) -> str:
    """A perception record as a short label: ``oracle``, ``noisy (miss 0.1, jitter 0.05)``, ``learned``."""
    mode = str(record.get("mode"))
    noise = record.get("noise")
    if mode == "noisy" and isinstance(noise, dict):
        parts = [f"{NOISE_NAMES[k]} {noise[k]:g}" for k in NOISE_NAMES if noise.get(k)]
        return f"noisy ({', '.join(parts)})" if parts else mode
    return mode


def node_row_quality(path: Path, split: str) -> dict:
    """Recall and precision of the node rows of ``split``'s states against the categories with
    a visible instance (``visibility/pixels > 0``), over every (state, category)."""
    import h5py

    hits = rows = visible = 0
    with h5py.File(path, "r") as fh:
        for g in fh["scenes"].values():
            if g.attrs.get("split") != split:
                continue
            present = g["detections/present"][()].astype(bool)
            seen = g["visibility/pixels"][()] > 0
            hits, rows, visible = hits + int((present & seen).sum()), rows + int(present.sum()), visible + int(seen.sum())
    return {"recall": hits / visible if visible else None, "precision": hits / rows if rows else None,
            "states_split": split}


def load_points(specs: list[str], split: str) -> list[Point]:
    """The dial's datasets, checked to be one recipe's with the same ``split`` episodes."""
    from toolkit.offline.dataset import open_dataset
    from toolkit.offline.perception import perception_of
    from toolkit.offline.presets import config_from_json

    points, recipes, episodes = [], [], []
    for spec in specs:
        label, value = split_label(spec)
        path = Path(value)
        if not path.is_file():
            raise CrgnavError(f"dataset {path} not found")
        ds = open_dataset(path, splits=(split,), load_observations=False)
        record = perception_of(ds.attrs)
        recipe = config_from_json(ds.attrs["build_config"]).to_dict()
        recipes.append({k: v for k, v in recipe.items() if k not in PERCEPTION_KEYS})
        episodes.append(([s.scene_id for s in ds.scenes], ds.episodes[split].tolist() if split in ds.episodes else []))
        points.append(Point(path, label or perception_label(record), record, node_row_quality(path, split),
                            ds.fingerprint))
    for p, recipe, eps in zip(points[1:], recipes[1:], episodes[1:]):
        if recipe != recipes[0]:
            diff = sorted(k for k in set(recipe) | set(recipes[0]) if recipe.get(k) != recipes[0].get(k))
            raise CrgnavError(f"{p.path} is not a build of {points[0].path}'s recipe with another perception "
                              f"(they differ in {', '.join(diff)}): the dial compares one recipe's rooms")
        if eps != episodes[0]:
            raise CrgnavError(f"{p.path} has other {split} episodes than {points[0].path}: the dial compares "
                              "the same episodes")
    keys = [p.key for p in points]
    if len(set(keys)) < len(keys):
        raise CrgnavError("two datasets have the same label (" + ", ".join(p.label for p in points) +
                          "): name them LABEL=PATH")
    return points


# ---------------------------------------------------------------------- the agents
def load_agents(single: list[str], matched: list[str], n_points: int) -> list[Agent]:
    agents = []
    for spec in single:
        label, value = split_label(spec)
        agents.append(Agent(label or value, dict.fromkeys(range(n_points), Path(value))))
    for spec in matched:
        label, value = split_label(spec)
        if label is None:
            raise CrgnavError(f"--matched {spec!r}: give it as LABEL=CKPT,CKPT,... (one checkpoint per dataset)")
        paths = [Path(v) for v in value.split(",")]
        if len(paths) != n_points:
            raise CrgnavError(f"--matched {label!r} names {len(paths)} checkpoints for {n_points} datasets "
                              "(one per dataset, in their order)")
        agents.append(Agent(label, dict(enumerate(paths)), matched=True))
    if not agents:
        raise CrgnavError("no agents: give --agent LABEL=CKPT or --matched LABEL=CKPT,...")
    keys = [a.key for a in agents]
    if len(set(keys)) < len(keys):
        raise CrgnavError("two agents have the same label (" + ", ".join(a.label for a in agents) + ")")
    return agents


def check_agents(agents: list[Agent], points: list[Point], split: str) -> None:
    """Every checkpoint reads every dataset it is scored on (the observation contract with the
    perception waived), before any cell is scored."""
    from toolkit.io import load_torch
    from toolkit.models.checkpoint import check_compatible
    from toolkit.models.weights import SUFFIX, load_weights
    from toolkit.offline.dataset import open_dataset

    loaded = {}
    for i, point in enumerate(points):
        ds = open_dataset(point.path, splits=(split,), load_observations=False)
        for agent in agents:
            path = agent.checkpoints.get(i)
            if path is None:
                continue
            if not path.is_file():
                raise CrgnavError(f"agent {agent.label!r}: checkpoint {path} not found")
            if path not in loaded:
                loaded[path] = load_weights(path) if path.suffix == SUFFIX else load_torch(path)
                if not isinstance(loaded[path], dict):
                    raise CrgnavError(f"{path} is not a crgnav agent checkpoint")
            check_compatible(loaded[path], ds, path, perception_shift=True)


# ---------------------------------------------------------------------- the cells
def cell_path(out: Path, point: Point, agent: Agent) -> Path:
    return out / "cells" / point.key / f"{agent.key}.json"


def finished(path: Path, point: Point, checkpoint: Path) -> dict | None:
    """The cell's result, or None when it is not scored yet; one scored for another checkpoint
    or dataset is refused (a rerun with other inputs into the same OUT)."""
    if not path.exists():
        return None
    try:
        cell = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        raise CrgnavError(f"{path} is not a result file (remove it to score the cell again)") from None
    if not isinstance(cell, dict) or cell.get("agent") != str(checkpoint) or \
            cell.get("dataset_fingerprint") != point.fingerprint:
        raise CrgnavError(f"{path} was scored for another checkpoint or dataset than {checkpoint} on "
                          f"{point.path}; remove it or choose another --out")
    return cell


def score(args: argparse.Namespace, path: Path, point: Point, checkpoint: Path) -> None:
    from toolkit.cli import main as toolkit_main

    path.parent.mkdir(parents=True, exist_ok=True)
    argv = ["evaluate", "--dataset", str(point.path), "--split", args.split, "--agent", str(checkpoint),
            "--runs", str(args.runs), "--seed", str(args.seed), "--acting", args.acting,
            "--resamples", str(args.resamples), "--perception-shift", "--json", str(path),
            *(["--episodes-limit", str(args.episodes_limit)] if args.episodes_limit else []),
            *(x for m in args.model for x in ("--model", m))]
    print(f"\n== toolkit {' '.join(argv)}", flush=True)
    code = toolkit_main(argv)
    if code != 0:
        raise CrgnavError(f"scoring {checkpoint} on {point.path} failed (exit status {code}); fix it and rerun")


def collect(out: Path, points: list[Point], agents: list[Agent]) -> list[dict]:
    """One row per scored cell: agent, dataset, SR and SPL with their intervals."""
    rows = []
    for agent in agents:
        for i, point in enumerate(points):
            checkpoint = agent.checkpoints.get(i)
            cell = None if checkpoint is None else finished(cell_path(out, point, agent), point, checkpoint)
            if cell is None:
                continue
            iv = cell.get("intervals") or {}
            shift = cell.get("perception") or {}
            rows.append({"agent": agent.label, "dataset": point.label, "dataset_index": i,
                         "checkpoint": str(checkpoint), "sr": cell["overall"]["sr"], "spl": cell["overall"]["spl"],
                         "sr_interval": [iv["sr"]["low"], iv["sr"]["high"]] if "sr" in iv else None,
                         "spl_interval": [iv["spl"]["low"], iv["spl"]["high"]] if "spl" in iv else None,
                         "runs": cell["runs"], "trained_on": (shift.get("checkpoint") or {}).get("mode"),
                         "perception_differs": shift.get("differs"),
                         "json": str(cell_path(out, point, agent).relative_to(out))})
    return rows


def paired_changes(out: Path, points: list[Point], agents: list[Agent], rows: list[dict], resamples: int,
                   seed: int) -> list[dict]:
    """Each agent's SR on every dataset after the first minus its SR on the first, paired on
    the same episodes (each episode's success averaged over the runs): the difference with its
    95 % interval and p-value from :func:`toolkit.stats.paired_difference` (rooms, then
    episodes). A matched agent's pair is its two checkpoints, each on its own dataset."""
    from toolkit.compare import load_result
    from toolkit.stats import paired_difference

    if resamples <= 0:
        return []
    by = {(r["agent"], r["dataset_index"]): r for r in rows}
    changes = []
    for agent in agents:
        first = by.get((agent.label, 0))
        if first is None:
            continue
        a = load_result(out / first["json"])
        where = {k: i for i, k in enumerate(a.keys)}
        for i in range(1, len(points)):
            r = by.get((agent.label, i))
            if r is None:
                continue
            b = load_result(out / r["json"])
            if sorted(b.keys) != sorted(a.keys):
                raise CrgnavError(f"{out / r['json']} and {out / first['json']} score different episodes "
                                  "(another --episodes-limit?): remove one and rerun")
            order = np.array([where[k] for k in b.keys])
            c = paired_difference(a.success.mean(0)[order], b.success.mean(0), b.rooms, resamples=resamples,
                                  seed=seed)
            changes.append({"agent": agent.label, "dataset": points[i].label, "dataset_index": i,
                            "against": points[0].label, "sr_change": c.difference, "low": c.low, "high": c.high,
                            "p_value": c.p_value})
    return changes


# ---------------------------------------------------------------------- the report
def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def quality_text(q: dict) -> str:
    return f"recall {_pct(q['recall'])} %, precision {_pct(q['precision'])} %"


def write_report(out: Path, points: list[Point], agents: list[Agent], rows: list[dict], split: str,
                 resamples: int = 0, seed: int = 0) -> str:
    by = {(r["agent"], r["dataset_index"]): r for r in rows}
    header = ["Agent", *(p.label for p in points)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
             "| node rows | " + " | ".join(quality_text(p.quality) for p in points) + " |"]
    for agent in agents:
        cells = []
        for i in range(len(points)):
            r = by.get((agent.label, i))
            if r is None:
                cells.append("-")
                continue
            iv = f" [{_pct(r['sr_interval'][0])}, {_pct(r['sr_interval'][1])}]" if r["sr_interval"] else ""
            mark = " *" if r["trained_on"] is not None and not r["perception_differs"] else ""
            cells.append(f"{_pct(r['sr'])}{iv} / {r['spl']:.3f}{mark}")
        lines.append(f"| {agent.label} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + (
        f"\n\n{split.capitalize()} split; SR in % with its 95 % hierarchical bootstrap interval (rooms, then "
        "episodes), then SPL. Node rows: recall and precision against the categories with a visible instance, "
        f"over the {split} split's states. *: the agent scored on the perception it was trained on (the other "
        "cells: toolkit evaluate --perception-shift, on another perception or one the checkpoint does not "
        "record).\n")
    changes = paired_changes(out, points, agents, rows, resamples, seed)
    if changes:
        text += (f"\n| Agent | Dataset | SR change against {points[0].label} [95% CI] | p |\n|---|---|---|---|\n"
                 + "".join(f"| {c['agent']} | {c['dataset']} | {100 * c['sr_change']:+.1f} "
                           f"[{100 * c['low']:+.1f}, {100 * c['high']:+.1f}] | {c['p_value']:.4f} |\n" for c in changes)
                 + "\nPaired on the same episodes (each episode's success averaged over the runs; bootstrap over "
                   "rooms, then episodes).\n")
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "perception_dial.md") as tmp:
        tmp.write_text(text)
    write_json(out / "perception_dial.json", {
        "split": split,
        "datasets": [{"label": p.label, "path": str(p.path), "perception": p.perception, "node_rows": p.quality,
                      "dataset_fingerprint": p.fingerprint} for p in points],
        "agents": [{"label": a.label, "matched": a.matched,
                    "checkpoints": [str(a.checkpoints[i]) if i in a.checkpoints else None
                                    for i in range(len(points))]} for a in agents],
        "cells": rows, "changes": changes})
    if rows:
        plot(points, agents, rows, out / "perception_dial.png", split)
    return text


def plot(points: list[Point], agents: list[Agent], rows: list[dict], path: Path, split: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from toolkit.visualize.common import AGENT_COLORS, PAGE_WIDTH, print_style, save_figure

    with print_style():
        fig, ax = plt.subplots(figsize=(max(PAGE_WIDTH / 2, 1.1 * len(points) + 0.8), 2.6), layout="constrained")
        for k, agent in enumerate(agents):
            mine = sorted((r for r in rows if r["agent"] == agent.label), key=lambda r: r["dataset_index"])
            if not mine:
                continue
            x = np.array([r["dataset_index"] for r in mine])
            y = np.array([100 * r["sr"] for r in mine])
            low = np.array([100 * r["sr_interval"][0] if r["sr_interval"] else 100 * r["sr"] for r in mine])
            high = np.array([100 * r["sr_interval"][1] if r["sr_interval"] else 100 * r["sr"] for r in mine])
            color = AGENT_COLORS[k % len(AGENT_COLORS)]
            ax.errorbar(x, y, yerr=[y - low, high - y], fmt="--s" if agent.matched else "-o", color=color,
                        capsize=2, label=agent.label)
        ax.set_xticks(range(len(points)))
        ax.set_xticklabels([f"{textwrap.fill(p.label, 16)}\nR {_pct(p.quality['recall'])} / "
                            f"P {_pct(p.quality['precision'])}" for p in points])
        ax.set_xlim(-0.4, len(points) - 0.6)
        ax.set_ylim(0, 100)
        ax.set_ylabel(f"SR (%, {split} split)")
        ax.set_xlabel("perception (node-row recall / precision, %)")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(loc="best", frameon=False)
        save_figure(fig, path, dpi=300)


# ---------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", required=True, metavar="[LABEL=]PATH",
                   help="one recipe's builds with different perception, in the figure's order")
    p.add_argument("--agent", action="append", default=[], metavar="LABEL=CKPT",
                   help="a checkpoint scored on every dataset (repeatable)")
    p.add_argument("--matched", action="append", default=[], metavar="LABEL=CKPT,...",
                   help="one checkpoint per dataset, each scored on its own (repeatable)")
    p.add_argument("--out", type=Path, default=Path("runs/perception_dial"))
    p.add_argument("--split", default="test", choices=("val", "test"))
    p.add_argument("--runs", type=int, default=3, help="sampled evaluation runs per cell")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--acting", default="sample", choices=("sample", "greedy"))
    p.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples of the intervals")
    p.add_argument("--episodes-limit", type=int, default=None, help="score K episodes per cell (a quick look)")
    p.add_argument("--model", action="append", default=[], metavar="MODULE:CLASS",
                   help="a model kind of your own the checkpoints record (as toolkit evaluate --model)")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from the scored cells")
    args = p.parse_args(argv)
    return report_errors(f"experiments/{Path(__file__).name}", lambda: run(args),
                         interrupted="interrupted: scored cells are kept; rerun the same command to continue")


def run(args: argparse.Namespace) -> int:
    points = load_points(args.datasets, args.split)
    agents = load_agents(args.agent, args.matched, len(points))
    if not args.report_only:
        check_agents(agents, points, args.split)
        for agent in agents:  # agent by agent, so that an interrupted dial leaves whole lines
            for i, point in enumerate(points):
                checkpoint = agent.checkpoints.get(i)
                path = cell_path(args.out, point, agent)
                if checkpoint is None or finished(path, point, checkpoint) is not None:
                    continue
                score(args, path, point, checkpoint)
                write_report(args.out, points, agents, collect(args.out, points, agents), args.split,
                             args.resamples, args.seed)
    print(write_report(args.out, points, agents, collect(args.out, points, agents), args.split,
                       args.resamples, args.seed))
    print(f"wrote {args.out / 'perception_dial.md'}, .json and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
