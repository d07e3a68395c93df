"""Table 1 side by side: the field's ObjectNav methods trained and scored on crgnav's rooms,
ranked against the ranking the seed paper's Table 1 reports on AI2-THOR.

    python experiments/zoo.py --dataset datasets/build/standard.h5 --schemes own --seeds 0 1 2
    python experiments/zoo.py --dataset datasets/build/standard.h5 --schemes recipe --seeds 0

Two schemes (``--schemes``):

- ``own``    (a) every method by its own paper's training scheme (A3C alone for WE, SP, SAVN,
             ORG and HOZ, imitation then A3C for VTNet, behaviour cloning + DAgger + A3C for
             the Baseline and CRG-TSR), at the same CPU budget (``--budget``, the A3C steps
             and the pretraining recipe of ``experiments/paper_tables.py``'s budgets);
- ``recipe`` (b) every method under crgnav's one recipe: ``toolkit pretrain``'s defaults
             (behaviour cloning + DAgger) with ``--model KIND``, then A3C on the policy alone.

Every stage is the ordinary ``toolkit`` command, run and resumed by
``paper_tables.Campaign`` in ``OUT/seed<S>/{pretrain,finetune}/<job>/``; the test-split scores
are ``OUT/seed<S>/eval/<agent>.json`` (3 sampled runs). A method whose
kind is not registered (a comparison method not yet in this checkout) is left out with a
note. After every stage ``OUT/zoo.md`` and ``OUT/zoo.json`` are rewritten from what has
finished: per method the mean over training seeds, the 95 % hierarchical bootstrap interval
(seeds, rooms, episodes: :mod:`toolkit.stats`), the spread of the seeds' SRs, SPL and both on
L_opt >= 5, how the episodes ended, training minutes, parameters and A3C env steps/s; and the
fidelity figure: Spearman's rho and Kendall's tau between crgnav's SR and the paper's SR
over the methods scored, with both rankings side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_tables import (  # noqa: E402
    BUDGETS,
    FINETUNE,
    PRETRAIN,
    Campaign,
    eval_path,
    scored_files,
    seed_intervals,
)

from toolkit.errors import CrgnavError, report_errors  # noqa: E402
from toolkit.io import atomic_path, write_json  # noqa: E402


@dataclass(frozen=True)
class Method:
    label: str
    kind: str  # the --model kind
    paper_sr: float  # the seed paper's Table 1 on AI2-THOR (ALL): SR in %, SPL
    paper_spl: float
    own: str  # (a): the agent of its own scheme, "a3c:<FINETUNE job>"
    options: tuple[str, ...] = ()  # --model-option NAME=VALUE of the kind (both schemes)

    @property
    def recipe_job(self) -> str:
        """The job of (b): crgnav's recipe with this method's model."""
        return {"crg-tsr": "full", "baseline": "baseline", "random": "random"}.get(self.kind, "recipe-" + self.label.lower().replace("+", "-"))


# The seed paper's Table 1 (CRG-TSR, from the methods' own papers), in its order.
METHODS = (
    Method("Random", "random", 8.0, 0.036, "random"),  # no training: the floor of both schemes
    Method("WE", "we", 33.0, 0.147, "a3c:we"),
    Method("SP", "sp", 35.1, 0.155, "a3c:sp"),
    Method("SAVN", "savn", 40.8, 0.161, "a3c:savn"),
    Method("ORG", "org", 65.3, 0.375, "a3c:org"),
    Method("ORG+TPN", "org", 69.3, 0.394, "a3c:org-tpn", ("tpn=true",)),
    Method("HOZ", "hoz", 70.6, 0.400, "a3c:hoz"),
    Method("VTNet", "vtnet", 72.2, 0.449, "a3c:vtnet"),
    Method("Baseline", "baseline", 66.2, 0.352, "a3c:baseline"),
    Method("CRG-TSR", "crg-tsr", 80.0, 0.456, "a3c:full"),
)
SCHEMES = {"own": "(a) each method by its own paper's training scheme",
           "recipe": "(b) each method under crgnav's recipe (behaviour cloning + DAgger, then A3C)"}


def add_recipe_jobs() -> None:
    """(b)'s jobs in paper_tables' job tables: ``pretrain --model KIND`` at the budget's recipe,
    then A3C from it (FINETUNE_PRETRAINED). The Baseline's and CRG-TSR's are its own rows'."""
    for m in METHODS:
        job = m.recipe_job
        if job not in PRETRAIN and m.kind != "random":
            PRETRAIN[job] = ["--model", m.kind, *(x for o in m.options for x in ("--model-option", o))]
            FINETUNE[job] = (job, [])


def available(m: Method, scheme: str) -> str | None:
    """Why ``m`` cannot run under ``scheme`` in this checkout, or None."""
    from toolkit.models.registry import MODEL_KINDS

    if m.kind == "random":
        return None
    if m.kind not in MODEL_KINDS:
        return f"model kind {m.kind!r} is not in this checkout"
    if scheme == "own" and m.own.partition(":")[2] not in FINETUNE:
        return f"its own scheme ({m.own}) is not a job of experiments/paper_tables.py"
    return None


def agent_of(m: Method, scheme: str) -> str:
    if m.kind == "random":
        return "random"
    return m.own if scheme == "own" else f"a3c:{m.recipe_job}"


# ---------------------------------------------------------------------- the table
def _last(path: Path, key: str) -> float | None:
    """``key`` of the last line of a log.jsonl that has it."""
    if not path.exists():
        return None
    value = None
    for line in path.read_text().splitlines():
        try:
            value = json.loads(line).get(key, value)
        except (json.JSONDecodeError, AttributeError):
            continue
    return value


def training_cost(out: Path, seed: int, agent: str) -> dict:
    """Minutes of training (pretraining + A3C, from the runs' logs), A3C env steps per second of
    its wall time, and the model's parameter count, for ``agent``'s runs of ``seed``."""
    from toolkit.io import load_torch
    from toolkit.models import build_model
    from toolkit.models.checkpoint import checkpoint_config

    job = agent.partition(":")[2]
    if job not in FINETUNE:  # an agent without training (Random)
        return {}
    init_job = FINETUNE[job][0]
    fine = out / f"seed{seed}" / "finetune" / job
    pre_elapsed = _last(out / f"seed{seed}" / "pretrain" / init_job / "log.jsonl", "elapsed") if init_job else 0.0
    fine_elapsed = _last(fine / "log.jsonl", "elapsed")
    steps = _last(fine / "log.jsonl", "steps")
    if pre_elapsed is None or fine_elapsed is None:
        return {}
    minutes = (pre_elapsed + fine_elapsed) / 60
    cost = {"minutes": minutes, "a3c_steps_per_s": steps / fine_elapsed if steps and fine_elapsed else None}
    if (fine / "best.pt").exists():
        ckpt = load_torch(fine / "best.pt")
        model = build_model(checkpoint_config(ckpt, str(fine / "best.pt")))
        cost["parameters"] = sum(p.numel() for p in model.parameters())
    return cost


def method_result(out: Path, seeds: list[int], agent: str, resamples: int) -> dict | None:
    """Test-split metrics of ``agent`` over the seeds that have a score: means over seeds and
    episodes with 95 % intervals (hierarchical bootstrap), the seeds' SRs, failures, costs."""
    files = scored_files(out, agent, seeds)
    if not files:
        return None
    scored = [s for s in seeds if eval_path(out, s, agent).exists()]
    res: dict = {"agent": agent, "seeds": scored, "files": [str(f) for f in files], **seed_intervals(files, resamples)}
    data = [json.loads(f.read_text()) for f in files]
    for metric in ("sr_l5", "spl_l5"):  # every seed plays the same episodes: the mean of the seeds' means
        res[metric] = float(np.mean([d["overall"][metric] for d in data]))
    res["failures"] = {k: float(np.mean([d["failures"][k] for d in data])) for k in ("done_not_goal", "timeout")}
    costs = [c for s in scored if (c := training_cost(out, s, agent))]
    for key in ("minutes", "a3c_steps_per_s", "parameters"):
        vals = [c[key] for c in costs if c.get(key) is not None]
        res[key] = float(np.mean(vals)) if vals else None
    return res


def fidelity(rows: list[tuple[Method, dict]]) -> dict:
    """Rank agreement of crgnav's SR with the paper's over the methods scored."""
    from toolkit.stats import kendall_tau, ranks, spearman_rho

    ours = [r["sr"]["mean"] for _, r in rows]
    paper = [m.paper_sr for m, _ in rows]
    # rank 1 = the best SR
    ours_rank, paper_rank = ranks([-x for x in ours]), ranks([-x for x in paper])
    swaps = [f"{a.label} / {b.label}" for i, (a, _) in enumerate(rows) for j, (b, _) in enumerate(rows)
             if i < j and (ours[i] - ours[j]) * (paper[i] - paper[j]) < 0]
    return {"methods": [m.label for m, _ in rows], "spearman_rho": spearman_rho(ours, paper),
            "kendall_tau": kendall_tau(ours, paper), "rank_crgnav": ours_rank.tolist(),
            "rank_paper": paper_rank.tolist(), "swapped_pairs": swaps}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def write_zoo(out: Path, seeds: dict[str, list[int]], schemes: list[str], resamples: int) -> str:
    parts, data = [], {}
    for scheme in schemes:
        rows, missing = [], []
        for m in METHODS:
            why = available(m, scheme)
            res = None if why else method_result(out, seeds[scheme], agent_of(m, scheme), resamples)
            if res is None:
                missing.append(f"{m.label} ({why or 'not trained yet'})")
            else:
                rows.append((m, res))
        header = ["Method", "Seeds", "SR (ALL) [95% CI]", "SR per seed", "SPL (ALL) [95% CI]", "SR (L>=5)",
                  "SPL (L>=5)", "Done off goal", "Time-out", "Train min", "Params", "A3C steps/s",
                  "Paper SR / SPL", "Rank (crgnav / paper)"]
        fid = fidelity(rows) if len(rows) >= 2 else None
        lines = [f"**Table 1 {SCHEMES[scheme]}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for i, (m, r) in enumerate(rows):
            sr, spl = r["sr"], r["spl"]
            rank = f"{fid['rank_crgnav'][i]:g} / {fid['rank_paper'][i]:g}" if fid else "-"
            cells = [m.label, str(len(r["seeds"])),
                     f"{100 * sr['mean']:.1f} [{100 * sr['low']:.1f}, {100 * sr['high']:.1f}]",
                     " / ".join(f"{100 * v:.1f}" for v in sr["per_seed"]),
                     f"{spl['mean']:.3f} [{spl['low']:.3f}, {spl['high']:.3f}]",
                     _pct(r["sr_l5"]), f"{r['spl_l5']:.3f}",
                     _pct(r["failures"]["done_not_goal"]), _pct(r["failures"]["timeout"]),
                     "-" if r["minutes"] is None else f"{r['minutes']:.1f}",
                     "-" if r["parameters"] is None else f"{r['parameters'] / 1e6:.2f}M",
                     "-" if r["a3c_steps_per_s"] is None else f"{r['a3c_steps_per_s']:.0f}",
                     f"{m.paper_sr:.1f} / {m.paper_spl:.3f}", rank]
            lines.append("| " + " | ".join(cells) + " |")
        if fid:
            lines += ["", f"Fidelity over {len(rows)} methods: Spearman's rho {fid['spearman_rho']:.2f}, Kendall's "
                          f"tau {fid['kendall_tau']:.2f}; pairs ranked the other way round than in the paper: "
                          f"{', '.join(fid['swapped_pairs']) or 'none'}."]
        if missing:
            lines += ["", "Not in this table: " + "; ".join(missing) + "."]
        parts.append("\n".join(lines))
        data[scheme] = {"methods": {m.label: {"kind": m.kind, "paper_sr": m.paper_sr, "paper_spl": m.paper_spl, **r}
                                    for m, r in rows},
                        "fidelity": fid, "missing": missing, "seeds": seeds[scheme]}
    text = "\n\n".join(parts) + (
        "\n\nTest split of the dataset; SR in %, SPL in [0, 1]. Mean over training seeds and episodes (each seed's "
        "3 sampled evaluation runs averaged per episode) with the 95 % hierarchical bootstrap interval (training "
        "seeds, test rooms, episodes within rooms); SR per seed: each seed's mean. Done off goal / Time-out: shares "
        "of the episodes. Train min: pretraining + A3C wall minutes from the runs' logs (mean over seeds). "
        "Paper: the seed paper's Table 1 on AI2-THOR. Rank 1 = the highest SR.\n")
    with atomic_path(out / "zoo.md") as tmp:
        tmp.write_text(text)
    write_json(out / "zoo.json", data)
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("datasets/build/standard.h5"))
    p.add_argument("--out", type=Path, default=Path("runs/zoo"))
    p.add_argument("--schemes", nargs="+", default=list(SCHEMES), choices=list(SCHEMES))
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="training seeds (default: 0 1 2 for own, 0 for recipe)")
    p.add_argument("--methods", nargs="+", default=None, choices=[m.label for m in METHODS],
                   help="train only these (the table shows every method scored)")
    p.add_argument("--budget", default="cpu", choices=list(BUDGETS))
    p.add_argument("--workers", type=int, default=2, help="A3C worker processes")
    p.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples of the intervals")
    p.add_argument("--tables-only", action="store_true", help="only rewrite zoo.md from finished runs")
    args = p.parse_args(argv)
    return report_errors(f"experiments/{Path(__file__).name}", lambda: run(args),
                         interrupted="interrupted: finished stages are kept; rerun the same command to continue")


def run(args: argparse.Namespace) -> int:
    if not args.dataset.exists():
        raise CrgnavError(f"dataset {args.dataset} not found (toolkit build-dataset --preset standard)")
    add_recipe_jobs()
    seeds = {s: args.seeds or ([0, 1, 2] if s == "own" else [0]) for s in SCHEMES}
    campaign = Campaign(args.dataset, args.out, BUDGETS[args.budget], args.workers)
    if not args.tables_only:
        for scheme in args.schemes:
            for seed in seeds[scheme]:
                for m in METHODS:
                    if (args.methods and m.label not in args.methods) or available(m, scheme):
                        continue
                    campaign.evaluate(seed, agent_of(m, scheme), greedy=False)
                    write_zoo(args.out, seeds, list(SCHEMES), args.resamples)
    print(write_zoo(args.out, seeds, list(SCHEMES), args.resamples))
    return 0


if __name__ == "__main__":
    sys.exit(main())
