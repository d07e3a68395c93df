"""The paper's tables on our benchmark: every row trained and scored with the toolkit's own
commands, for several seeds, written as markdown tables with mean (std) over seeds.

    python experiments/paper_tables.py --dataset datasets/build/standard.h5 --seeds 0 1 2

Tables (``--tables``, default all, in this order):
- ``main``        Table 1: Random, WE (A3C only, its own recipe: ``WE_RECIPE``), Baseline
                  (behaviour cloning; + A3C), CRG-TSR without pre-training (A3C only),
                  pre-training only (behaviour cloning), pre-training + A3C.
- ``components``  Table 3: CRG / Temporal / Spatial / Region on and off.
- ``graph``       Table 6: adjacency construction (learned CRG, distance, attention, recurrent).
- ``seq_len``     Table 4: L in {1, 2, 4, 6, 8}.
- ``pretraining`` supplementary Table: pre-training data from the expert, from random walks
                  labelled by the expert, and none.
- ``switches``    the recipe's own switches (goal head, target token, optimal-set loss, action
                  feedback) one at a time, scored on the *val* split: the table the recipe's
                  choices are made from (docs/design.md, "The recipe").

Budget (``--budget``, see BUDGETS): on the 2-core CPU the ablation tables score the
*pre-trained* (behaviour-cloning) agent of each variant, because a few minutes of A3C per row
is far too little to separate architectures (the paper trains each row for 2M-6M episodes);
the main and pre-training tables also fine-tune with A3C for a fixed number of steps.

Every stage is the ordinary ``toolkit`` command with its own checkpoints, in
``OUT/seed<S>/{pretrain,finetune}/<job>/``; scores in ``OUT/seed<S>/eval/<agent>.json``. A
rerun skips finished stages and resumes interrupted ones, and shared rows (the full model
appears in four tables) are trained once per seed. Jobs run table by table, each table for
all seeds, so an interrupted campaign leaves whole tables behind. After every job
``OUT/tables.md`` and ``OUT/tables.json`` are rewritten from whatever has finished (a row
says over how many seeds it was averaged). Each row of ``tables.json`` carries
``recipe_hashes``, the recipe hashes its seeds' agents record (toolkit/provenance.py: one,
when the seeds are one recipe's); a row whose seeds come from several, or record one only in
part, gets a ``recipe_warning``, also printed under its table.

``--rows AGENT ...`` trains and scores only those rows of ``--tables`` (``bc:full``,
``a3c:scratch``, ...), to spend a budget on the rows a table still lacks.

``--archive DIR`` copies the small files that hold the findings (every score with its
per-episode records, each training run's ``results.json``, the stage log and the tables) to
DIR after every job, in OUT's layout: OUT holds checkpoints and is git-ignored, DIR is meant
to be committed, and ``--tables-only --out DIR`` rewrites the tables from it alone.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from toolkit.cli import main as toolkit_main
from toolkit.errors import CrgnavError, report_errors
from toolkit.io import append_jsonl, atomic_path, write_json
from toolkit.metrics import aggregate_runs
from toolkit.provenance import seeds_recipe_note

# Budgets. "cpu": toolkit pretrain's defaults (the recipe of docs/design.md, "Training":
# 6,000 expert trajectories, 1 epoch, 4 DAgger rounds on their new samples plus as many
# replayed; A3C on the policy alone), scored by one sampled run on all of the test split
# (standard's 2,400 episodes in 40 rooms: the rooms, not the sampling, set the interval) and
# no greedy run; "cpu-2026-12-16": the recipe the Table 1 run of
# docs/results.md used (12,000 trajectories, 3 epochs, 3 DAgger rounds of 4,000 on the whole
# aggregate, every val episode after every epoch); "paper": the paper's scale, for a GPU
# cluster and days; "tiny": a check that the campaign runs.
BUDGETS = {
    "tiny": {"pretrain": ["--episodes", "40", "--epochs", "1", "--val-episodes", "20", "--dagger", "1",
                          "--dagger-episodes", "20", "--d-model", "32", "--heads", "2", "--layers", "1",
                          "--hidden", "32", "--ffn-dim", "32", "--bc-hidden", "32", "--baseline-dim", "32"],
             "finetune_steps": 400, "eval_every": 20, "eval_episodes": 16, "eval_runs": 2},
    "cpu": {"pretrain": [], "finetune_steps": 40000, "eval_every": 1000, "eval_episodes": 0, "eval_runs": 1,
            "greedy": False},
    "cpu-2026-12-16": {"pretrain": ["--episodes", "12000", "--epochs", "3", "--dagger", "3", "--dagger-episodes", "4000",
                                    "--dagger-replay", "1000", "--val-sr-episodes", "0"],
                       "finetune_steps": 40000, "eval_every": 1000, "eval_episodes": 0, "eval_runs": 3},
    "paper": {"pretrain": ["--episodes", "20000", "--epochs", "3", "--dagger", "6", "--dagger-episodes", "8000",
                           "--dagger-replay", "1000", "--val-sr-episodes", "0"],
              "finetune_steps": 20_000_000, "eval_every": 10000, "eval_episodes": 0, "eval_runs": 3},
}
# A3C from a pre-trained model trains the policy alone (the extractor and the behaviour-cloning
# head stay as pre-trained) after a 10-update value warm-up; from scratch everything trains.
# Both at toolkit finetune's --lr, the paper's 1e-4 (docs/design.md, "A3C on the policy alone")
FINETUNE_PRETRAINED = ["--freeze-extractor", "--value-warmup", "10"]
FINETUNE_SCRATCH: list[str] = []
# WE's own training scheme (Wortsman et al. 2019, docs/models.md): A3C alone from scratch, the
# plain actor-critic LSTM (no behaviour-cloning prior, no goal head, one LSTM layer of 512),
# the current frame only, 50-step rollouts, gradient norm clipped at 100
WE_RECIPE = ["--model", "we", "--no-bc-prior", "--no-goal-head", "--lstm-layers", "1", "--hidden", "512",
             "--seq-len", "1", "--num-steps", "50", "--grad-clip", "100"]
# ORG's own training scheme (Du et al. 2020, docs/models.md): A3C alone from scratch on the
# object relation graph, the plain actor-critic LSTM of the authors' code (no behaviour-cloning
# prior, no goal head, two LSTM layers of 512), the current frame only; ORG+TPN adds the
# tentative policy, fitted by imitation of the expert at the deadlocks of the same rollouts,
# its window of 10 frames the memory it reads
ORG_RECIPE = ["--model", "org", "--no-bc-prior", "--no-goal-head", "--lstm-layers", "2", "--hidden", "512",
              "--seq-len", "1", "--num-steps", "50", "--grad-clip", "100"]
ORG_TPN_RECIPE = ["--model", "org", "--model-option", "tpn=true", "--no-bc-prior", "--no-goal-head", "--lstm-layers",
                  "2", "--hidden", "512", "--seq-len", "10", "--num-steps", "50", "--grad-clip", "100"]
# SP's (Yang et al. 2019, docs/models.md): A3C alone from scratch, as WE's; SAVN's code trains
# its Scene Priors GCN with the non-adaptive A3C runner and flags, so every switch but the model
# is WE's (the category graph is fitted on the training rooms when the model is built)
SP_RECIPE = ["--model", "sp", *WE_RECIPE[2:]]
# HOZ (Zhang et al. 2021), A3C alone from scratch as in its paper: the authors' A3C (their
# code: a 2-layer LSTM of 512, 50-step rollouts as SAVN's), the zone graph fitted on the
# training rooms by `finetune` itself, the current frame only (docs/models.md, the HOZ section)
HOZ_RECIPE = ["--model", "hoz", "--no-bc-prior", "--no-goal-head", "--lstm-layers", "2", "--hidden", "512",
              "--seq-len", "1", "--num-steps", "50", "--grad-clip", "100"]
# SAVN's own training scheme (Wortsman et al. 2019, docs/models.md): WE's navigator and A3C
# switches, trained from scratch by MAML over whole episodes (rl/meta.py; --num-steps unused),
# one meta-update per episode: an inner step on the learned interaction loss every 6 steps,
# at most 4 per episode, at 1e-4 (the kind's option defaults)
SAVN_RECIPE = ["--model", "savn", "--no-bc-prior", "--no-goal-head", "--lstm-layers", "1", "--hidden", "512",
               "--seq-len", "1", "--grad-clip", "100", "--envs-per-worker", "1"]
# VTNet's own training scheme (Du et al. 2021, docs/models.md): its visual transformer pretrained
# by imitation of the expert's optimal action in each state on the current frame (cross-entropy
# on one optimal action, no DAgger, no goal head; the authors' AdamW at lr 1e-4, weight decay
# 1e-4, batch 128, gradient norm clipped at 0.1), then A3C with the plain actor-critic LSTM (no
# behaviour-cloning prior: VTNet's policy does not read its pretraining head), 50-step rollouts,
# gradient norm clipped at 100; the campaign adds FINETUNE_PRETRAINED (the transformer frozen)
VTNET_RECIPE = ["--model", "vtnet", "--no-bc-prior", "--no-goal-head", "--seq-len", "1", "--loss", "expert",
                "--dagger", "0", "--lr", "1e-4", "--weight-decay", "1e-4", "--grad-clip", "0.1", "--batch-size", "128"]
VTNET_A3C_RECIPE = ["--num-steps", "50", "--grad-clip", "100"]

# pretraining jobs: key -> toolkit pretrain switches
PRETRAIN: dict[str, list[str]] = {
    "full": [],
    "baseline": ["--model", "baseline"],
    "detection": ["--model", "detection"],
    "none": ["--no-crg", "--no-temporal", "--no-spatial", "--no-region"],
    "crg-only": ["--no-temporal", "--no-spatial", "--no-region"],
    "tsr-only": ["--no-crg"],
    "no-region": ["--no-region"],
    "no-spatial": ["--no-spatial"],
    "no-temporal": ["--no-temporal"],
    "graph-distance": ["--graph", "distance"],
    "graph-attention": ["--graph", "attention"],
    "graph-recurrent": ["--graph", "recurrent"],
    "L1": ["--seq-len", "1"],
    "L2": ["--seq-len", "2"],
    "L6": ["--seq-len", "6"],
    "L8": ["--seq-len", "8"],
    "random-walks": ["--trajectories", "random"],
    "no-goal-head": ["--no-goal-head"],
    "no-target-token": ["--no-target-token"],
    "expert-loss": ["--loss", "expert"],
    "action-feedback": ["--action-feedback"],
    "vtnet": VTNET_RECIPE,
}
# A3C jobs: key -> (pretraining job that initializes it, or None = from scratch; extra switches)
FINETUNE: dict[str, tuple[str | None, list[str]]] = {
    "full": ("full", []),
    "scratch": (None, ["--model", "crg-tsr"]),
    "baseline": ("baseline", []),
    "detection": ("detection", []),
    "random-walks": ("random-walks", []),
    "we": (None, WE_RECIPE),
    "org": (None, ORG_RECIPE),
    "org-tpn": (None, ORG_TPN_RECIPE),
    "sp": (None, SP_RECIPE),
    "hoz": (None, HOZ_RECIPE),
    "savn": (None, SAVN_RECIPE),
    "vtnet": ("vtnet", VTNET_A3C_RECIPE),
}


@dataclass(frozen=True)
class Row:
    label: str
    agent: str  # "random", "bc:<pretrain job>" or "a3c:<finetune job>"
    marks: tuple[str, ...] = ()  # extra leading cells (the components table's check marks)
    paper: str = "-"  # the paper's SR / SPL (ALL) for the row, after its full A3C training


CHECK = "✓"
PAPER_FULL = "80.0 / 0.456"  # CRG-TSR, 2M episodes after pre-training
PAPER_SCRATCH = "79.4 / 0.462 (6M episodes)"  # CRG-TSR without pre-training
PAPER_BASELINE = "66.2 / 0.352"  # the Baseline (also Table 3's row without any component)
PAPER_WE = "33.0 / 0.147 (SAVN paper)"  # WE in Wortsman et al. 2019, AI2-THOR
TABLES: dict[str, tuple[str, tuple[str, ...], list[Row]]] = {
    "main": ("Table 1: comparison of navigation models", (), [
        Row("Random", "random", paper="8.0 / 0.036"),
        Row("WE: word embedding + image features, A3C only (Wortsman et al. 2019)", "a3c:we", paper=PAPER_WE),
        Row("Detection-only MLP, pre-training only (a reference, not in the paper)", "bc:detection"),
        Row("Detection-only MLP, pre-training + A3C (a reference, not in the paper)", "a3c:detection"),
        Row("Baseline pre-training only (behaviour cloning)", "bc:baseline"),
        Row("Baseline (pre-training + A3C)", "a3c:baseline", paper=PAPER_BASELINE),
        Row("CRG-TSR without pre-training (A3C only)", "a3c:scratch", paper=PAPER_SCRATCH),
        Row("CRG-TSR pre-training only (behaviour cloning)", "bc:full"),
        Row("CRG-TSR (pre-training + A3C)", "a3c:full", paper=PAPER_FULL),
    ]),
    "components": ("Table 3: components (behaviour-cloning agents)", ("CRG", "Temporal", "Spatial", "Region"), [
        Row("none", "bc:none", ("", "", "", ""), PAPER_BASELINE),
        Row("CRG only", "bc:crg-only", (CHECK, "", "", ""), "75.2 / 0.408"),
        Row("TSR only", "bc:tsr-only", ("", CHECK, CHECK, CHECK), "76.4 / 0.452"),
        Row("no Region", "bc:no-region", (CHECK, CHECK, CHECK, ""), "76.5 / 0.419"),
        Row("no Spatial", "bc:no-spatial", (CHECK, CHECK, "", CHECK), "77.0 / 0.426"),
        Row("no Temporal", "bc:no-temporal", (CHECK, "", CHECK, CHECK), "77.1 / 0.444"),
        Row("full CRG-TSR", "bc:full", (CHECK, CHECK, CHECK, CHECK), PAPER_FULL),
    ]),
    "graph": ("Table 6: graph construction (behaviour-cloning agents)", (), [
        Row("Distance", "bc:graph-distance", paper="78.3 / 0.447"),
        Row("Attention", "bc:graph-attention", paper="78.2 / 0.459"),
        Row("Recurrent", "bc:graph-recurrent", paper="77.5 / 0.437"),
        Row("CRG (learned E1, E2)", "bc:full", paper=PAPER_FULL),
    ]),
    "seq_len": ("Table 4: sequence length L (behaviour-cloning agents)", (), [
        Row("L = 1", "bc:L1", paper="77.2 / 0.449"), Row("L = 2", "bc:L2", paper="78.6 / 0.444"),
        Row("L = 4", "bc:full", paper=PAPER_FULL),
        Row("L = 6", "bc:L6", paper="77.9 / 0.447"), Row("L = 8", "bc:L8", paper="78.0 / 0.451"),
    ]),
    "pretraining": ("Supplementary table: pre-training data", (), [
        Row("none (A3C only)", "a3c:scratch", paper=PAPER_SCRATCH),
        Row("random walks, behaviour cloning", "bc:random-walks"),
        Row("random walks + A3C", "a3c:random-walks", paper="77.1 / 0.446"),
        Row("expert (Dijkstra), behaviour cloning", "bc:full"),
        Row("expert (Dijkstra) + A3C", "a3c:full", paper=PAPER_FULL),
    ]),
    "switches": ("The recipe's switches (behaviour-cloning agents)", (), [
        Row("the recipe (goal head, target token, optimal-set loss, no action feedback)", "bc:full"),
        Row("without the goal head", "bc:no-goal-head"),
        Row("without the target token (the paper's F)", "bc:no-target-token"),
        Row("cross-entropy on the expert's action instead of the optimal-set loss", "bc:expert-loss"),
        Row("with action feedback", "bc:action-feedback"),
    ]),
}
# the split each table is scored on: the recipe's switches are chosen on the val rooms, so
# their table never reads the test split
SPLITS = {"switches": "val"}


class Campaign:
    def __init__(self, dataset: Path, out: Path, budget: dict, workers: int) -> None:
        self.dataset, self.out, self.budget, self.workers = dataset, out, budget, workers

    def _stage(self, name: str, argv: list[str]) -> None:
        print(f"\n== {name}: toolkit {' '.join(argv)}", flush=True)
        t0 = time.perf_counter()
        code = toolkit_main(argv)
        minutes = (time.perf_counter() - t0) / 60
        # one line per stage as it ends, so the wall time survives an interrupted campaign
        self.out.mkdir(parents=True, exist_ok=True)
        append_jsonl(self.out / "campaign.jsonl", {"stage": name, "minutes": round(minutes, 2), "exit": code,
                                                   "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})
        if code != 0:
            raise CrgnavError(f"{name} failed (exit status {code}); fix it and rerun to continue")

    def pretrain_dir(self, seed: int, job: str) -> Path:
        return self.out / f"seed{seed}" / "pretrain" / job

    def finetune_dir(self, seed: int, job: str) -> Path:
        return self.out / f"seed{seed}" / "finetune" / job

    def eval_path(self, seed: int, agent: str, acting: str = "sample", split: str = "test") -> Path:
        return eval_path(self.out, seed, agent, acting, split)

    def pretrain(self, seed: int, job: str) -> Path:
        out = self.pretrain_dir(seed, job)
        if not (out / "results.json").exists():
            self._stage(f"pretrain {job} seed {seed}", [
                "pretrain", "--dataset", str(self.dataset), "--out", str(out), "--seed", str(seed),
                *self.budget["pretrain"], *PRETRAIN[job], *(["--resume"] if (out / "last.pt").exists() else [])])
        return out / "best.pt"

    def finetune(self, seed: int, job: str) -> Path:
        init_job, extra = FINETUNE[job]
        out = self.finetune_dir(seed, job)
        if not (out / "results.json").exists():
            init = ["--init", str(self.pretrain(seed, init_job))] if init_job else []
            recipe = FINETUNE_PRETRAINED if init_job else FINETUNE_SCRATCH
            k = self.budget["eval_episodes"]
            self._stage(f"finetune {job} seed {seed}", [
                "finetune", "--dataset", str(self.dataset), "--out", str(out), "--seed", str(seed),
                *init, *extra, *recipe, "--workers", str(self.workers),
                "--steps", str(self.budget["finetune_steps"]), "--eval-every", str(self.budget["eval_every"]),
                *(["--eval-episodes", str(k)] if k else []),
                *(["--resume"] if (out / "last.pt").exists() else [])])
        return out / "best.pt"

    def evaluate(self, seed: int, agent: str, greedy: bool = True, split: str = "test") -> None:
        """Score ``agent`` on ``split``: sampled actions (``eval_runs`` seeded runs) and, for a
        neural agent and with ``greedy``, greedy actions (one run)."""
        kind, _, job = agent.partition(":")
        greedy = greedy and self.budget.get("greedy", True)
        for acting in ("sample",) if kind == "random" or not greedy else ("sample", "greedy"):
            path = self.eval_path(seed, agent, acting, split)
            if path.exists():
                continue
            spec = {"random": lambda: "random", "bc": lambda: str(self.pretrain(seed, job)),
                    "a3c": lambda: str(self.finetune(seed, job))}[kind]()
            runs = self.budget["eval_runs"] if acting == "sample" else 1
            what = ("" if acting == "sample" else " greedy") + ("" if split == "test" else f" on {split}")
            self._stage(f"evaluate {agent} seed {seed}{what}", [
                "evaluate", "--dataset", str(self.dataset), "--split", split, "--agent", spec,
                "--seed", str(seed), "--acting", acting, "--runs", str(runs), "--json", str(path),
                *model_switch(agent)])


def model_switch(agent: str) -> list[str]:
    """``--model KIND`` of the job behind ``agent`` when its switches name one: evaluate
    imports a MODULE:CLASS kind of your own only when named (a rerun trains nothing first)."""
    kind, _, job = agent.partition(":")
    if kind == "bc":
        switches = PRETRAIN[job]
    elif kind == "a3c":
        init_job, switches = FINETUNE[job]
        switches = switches + (PRETRAIN[init_job] if init_job else [])
    else:
        return []
    return ["--model", switches[switches.index("--model") + 1]] if "--model" in switches else []


def eval_path(out: Path, seed: int, agent: str, acting: str = "sample", split: str = "test") -> Path:
    suffix = ("" if acting == "sample" else f"-{acting}") + ("" if split == "test" else f"-{split}")
    return out / f"seed{seed}" / "eval" / f"{agent.replace(':', '-')}{suffix}.json"


# ---------------------------------------------------------------------- tables
# the row every other row of a table is compared with, episode by episode
REFERENCE = {"main": "a3c:full", "components": "bc:full", "graph": "bc:full", "seq_len": "bc:full",
             "pretraining": "a3c:full", "switches": "bc:full"}
# bootstrap resamples of the tables rewritten after every job (the final table: --resamples)
PROGRESS_RESAMPLES = 1000


def scored_files(out: Path, agent: str, seeds: list[int], split: str = "test") -> list[Path]:
    """The evaluation files of ``agent`` on ``split``, one per training seed that has one."""
    return [p for seed in seeds if (p := eval_path(out, seed, agent, split=split)).exists()]


def seed_intervals(files: list[Path], resamples: int) -> dict:
    """Per metric (SR, SPL) of the training seeds' files: the mean over seeds and episodes,
    its 95 % hierarchical bootstrap interval (seeds, rooms, episodes within rooms) and each
    seed's mean. A CrgnavError if a file has no per-episode records."""
    from toolkit.compare import load_groups
    from toolkit.stats import bootstrap_mean

    paired = load_groups([",".join(map(str, files))], min_groups=1)
    out = {}
    for metric in ("sr", "spl"):
        values = paired.groups[0].values(metric)  # (S, E)
        iv = bootstrap_mean(values, paired.rooms, resamples=resamples, seed=0)
        out[metric] = {"mean": iv.mean, "low": iv.low, "high": iv.high, "per_seed": values.mean(1).tolist()}
    return out


def paired_with(reference: list[Path], files: list[Path], resamples: int) -> dict:
    """SR and SPL of ``files`` minus ``reference`` on the same episodes (toolkit compare):
    per metric the difference, its 95 % interval, p-value and minimum detectable effect."""
    from toolkit.compare import compare, load_groups

    paired = load_groups([",".join(map(str, reference)), ",".join(map(str, files))])
    row = compare(paired, resamples=resamples)["comparisons"][0]
    return {m: {k: row[m][k] for k in ("difference", "low", "high", "p_value", "mde")} for m in ("sr", "spl")}


def row_result(out: Path, agent: str, seeds: list[int], resamples: int = PROGRESS_RESAMPLES,
               split: str = "test") -> dict | None:
    """Aggregate of ``agent`` over the seeds that have a score (None if none has): the mean
    and sample std over every sampled evaluation run of every seed; SoftSPL and the distance
    to success (means over the seeds); ``intervals``, the hierarchical bootstrap of
    :func:`seed_intervals` (absent, with ``interval_note``, for files without per-episode
    records); ``sr_greedy``, the mean greedy SR over the seeds that have one."""
    runs, accs, greedy, recipes, extra = [], [], [], [], []
    kind, _, job = agent.partition(":")
    files = []
    for seed in seeds:
        path = eval_path(out, seed, agent, split=split)
        if not path.exists():
            continue
        files.append(path)
        data = json.loads(path.read_text())
        recipes.append((data.get("provenance") or {}).get("recipe_hash"))
        extra.append(data["overall"])
        for run in data["per_run"]:
            runs.append({"overall": run | {"episodes": data["overall"]["episodes"],
                                           "episodes_l5": data["overall"]["episodes_l5"]},
                         "per_room_type": {}})
        greedy_path = eval_path(out, seed, agent, "greedy", split)
        if greedy_path.exists():
            greedy.append(json.loads(greedy_path.read_text())["overall"]["sr"])
        pre = out / f"seed{seed}" / "pretrain" / job / "results.json"
        if kind == "bc" and pre.exists():
            accs.append(json.loads(pre.read_text())["best"]["val_accuracy"])
    if not runs:
        return None
    agg = aggregate_runs(runs)["overall"]
    agg["seeds"] = len(files)
    agg["runs"] = len(runs)
    for key in ("soft_spl", "dts", "dts_m"):
        values = [o[key] for o in extra if o.get(key) is not None]
        if values:
            agg[key] = sum(values) / len(values)
    try:
        agg["intervals"] = seed_intervals(files, resamples)
    except CrgnavError as exc:
        agg["interval_note"] = str(exc)
    agg["recipe_hashes"] = sorted({h for h in recipes if h is not None})
    warning = seeds_recipe_note(recipes, "seeds")
    if warning:
        agg["recipe_warning"] = warning
    if greedy:
        agg["sr_greedy"] = sum(greedy) / len(greedy)
    if accs:
        mean = sum(accs) / len(accs)
        agg["val_accuracy"] = mean
        agg["val_accuracy_std"] = (sum((a - mean) ** 2 for a in accs) / (len(accs) - 1)) ** 0.5 if len(accs) > 1 else 0.0
    return agg


def _interval_cell(agg: dict, metric: str, percent: bool) -> str:
    """``mean [low, high]`` (the bootstrap interval), or the mean alone without one."""
    scale, fmt = (100, ".1f") if percent else (1, ".3f")
    iv = (agg.get("intervals") or {}).get(metric)
    if iv is None:
        return f"{scale * agg[metric]:{fmt}}"
    return f"{scale * iv['mean']:{fmt}} [{scale * iv['low']:{fmt}}, {scale * iv['high']:{fmt}}]"


def _difference_cell(diff: dict | None) -> str:
    if diff is None:
        return "-"
    d = diff["sr"]
    return f"{100 * d['difference']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}], p {d['p_value']:.2g}"


FAILURE_COLUMNS = (("success", "Success"), ("done_not_goal", "Done off goal"),
                   ("done_target_out_of_view", "of which target not in view"), ("timeout", "Time-out"),
                   ("looping", "of which looping"), ("failures_target_seen", "Failures that saw the target"))


def failure_table(out: Path, seeds: list[int], rows: list[Row]) -> str:
    """How the test episodes of each row ended (sampled runs, mean over seeds and runs; %)."""
    header = ["Method", *(name for _, name in FAILURE_COLUMNS)]
    lines = ["**How the episodes ended (Table 1's rows, sampled actions)**", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        found = [json.loads(p.read_text()).get("failures") for seed in seeds
                 if (p := eval_path(out, seed, row.agent)).exists()]
        found = [f for f in found if f]
        if not found:
            continue
        cells = []
        for key, _ in FAILURE_COLUMNS:
            values = [f[key] for f in found if f.get(key) is not None]
            cells.append(f"{100 * sum(values) / len(values):.1f}" if values else "-")
        lines.append("| " + " | ".join([row.label, *cells]) + " |")
    lines.append("")
    lines.append("Shares of all episodes, except the last column (a share of the failed episodes). Looping: "
                 "timed out having visited fewer than 10 distinct states.")
    return "\n".join(lines)


def write_tables(out: Path, seeds: list[int], names: list[str], resamples: int = PROGRESS_RESAMPLES) -> str:
    parts, data = [], {}
    for name in names:
        title, mark_cols, rows = TABLES[name]
        reference = REFERENCE[name]
        split = SPLITS.get(name, "test")
        if split != "test":
            title += f" ({split} split)"
        ref_label = next(r.label for r in rows if r.agent == reference)
        header = ["Method", *mark_cols, "Seeds", "SR (ALL) [95% CI]", "SR per seed", "SPL (ALL) [95% CI]",
                  "SR (L_opt>=5)", "SPL (L_opt>=5)", "SoftSPL", "DTS (steps)", f"SR - {ref_label} [95% CI], p",
                  "SR greedy", "Val acc", "Paper SR / SPL"]
        lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        data[name] = {}
        warnings = []
        ref_files = scored_files(out, reference, seeds, split)
        for row in rows:
            agg = row_result(out, row.agent, seeds, resamples, split)
            if agg is not None and row.agent != reference and ref_files and "intervals" in agg:
                try:
                    agg["vs_reference"] = {"reference": reference,
                                           **paired_with(ref_files, scored_files(out, row.agent, seeds, split), resamples)}
                except CrgnavError as exc:  # the reference without records, or on other episodes
                    agg["vs_reference_note"] = str(exc)
            data[name][row.label] = {"agent": row.agent, **(agg or {})}
            if agg and "recipe_warning" in agg:
                warnings.append(f"Warning: row \"{row.label}\": {agg['recipe_warning']}.")
            if agg is None:
                cells = ["0", *["-"] * 10]
            else:
                acc = "-" if "val_accuracy" not in agg else f"{agg['val_accuracy']:.3f}" + (
                    f"({agg['val_accuracy_std']:.3f})" if agg["seeds"] > 1 else "")  # one seed: no spread
                greedy = f"{100 * agg['sr_greedy']:.1f}" if "sr_greedy" in agg else "-"
                per_seed = agg.get("intervals", {}).get("sr", {}).get("per_seed")
                cells = [str(agg["seeds"]), _interval_cell(agg, "sr", True),
                         " / ".join(f"{100 * v:.1f}" for v in per_seed) if per_seed else "-",
                         _interval_cell(agg, "spl", False), f"{100 * agg['sr_l5']:.1f}", f"{agg['spl_l5']:.3f}",
                         f"{agg['soft_spl']:.3f}" if "soft_spl" in agg else "-",
                         f"{agg['dts']:.2f}" if "dts" in agg else "-",
                         _difference_cell(agg.get("vs_reference")), greedy, acc]
            lines.append("| " + " | ".join([row.label, *row.marks, *cells, row.paper]) + " |")
        if warnings:
            lines += ["", *warnings]
        parts.append("\n".join(lines))
    if "main" in names:
        parts.append(failure_table(out, seeds, TABLES["main"][2]))
    text = "\n\n".join(parts) + (
        "\n\nTest split unless a table names another; SR in %, SPL and SoftSPL in [0, 1], DTS (distance to success at the episode's end) "
        "in optimal actions. Mean over training seeds and episodes (each seed's sampled evaluation runs averaged "
        "per episode) with the 95 % hierarchical bootstrap interval (training seeds, test rooms, episodes within "
        f"rooms; {resamples:,} resamples); a row scored without per-episode records has its mean alone. "
        "SR per seed: each seed's mean. SR - reference: the paired difference from the table's reference row on "
        "the same episodes (toolkit compare), its interval and p-value. SR greedy: argmax actions, mean over "
        "seeds. Val acc: the pre-training action accuracy on the validation rooms (behaviour-cloning rows; the "
        "paper's: 0.971), mean (sample std) over seeds. Paper: its SR (%) / SPL on AI2-THOR (ALL), every row "
        "after full A3C training (2M episodes unless noted).\n")
    with atomic_path(out / "tables.md") as tmp:
        tmp.write_text(text)
    write_json(out / "tables.json", data)
    return text


# the files --archive copies: OUT-relative patterns (no checkpoint, no history)
ARCHIVED = ("campaign.jsonl", "tables.md", "tables.json", "seed*/eval/*.json", "seed*/pretrain/*/results.json",
            "seed*/finetune/*/results.json")


def archive(out: Path, dest: Path) -> int:
    """Copy the files of :data:`ARCHIVED` from ``out`` to ``dest`` (same relative paths), each
    written atomically and only when new or changed; returns how many were copied."""
    copied = 0
    for pattern in ARCHIVED:
        for src in sorted(out.glob(pattern)):
            target = dest / src.relative_to(out)
            if target.exists() and target.read_bytes() == src.read_bytes():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(target) as tmp:
                shutil.copyfile(src, tmp)
            copied += 1
    return copied


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("datasets/build/standard.h5"))
    p.add_argument("--out", type=Path, default=Path("runs/experiments"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--tables", nargs="+", default=list(TABLES), choices=list(TABLES))
    p.add_argument("--budget", default="cpu", choices=list(BUDGETS))
    p.add_argument("--workers", type=int, default=2, help="A3C worker processes")
    p.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples of the final tables")
    p.add_argument("--tables-only", action="store_true", help="only rewrite tables.md from finished runs")
    p.add_argument("--rows", nargs="+", default=None, metavar="AGENT",
                   help="train and score only these rows of --tables, by agent (bc:full, a3c:scratch, ...); "
                        "the tables are still written from everything that has finished")
    p.add_argument("--archive", type=Path, default=None,
                   help="after every job, copy the scores, training summaries, stage log and tables here "
                        "(a folder to commit; --tables-only --out DIR reads it back)")
    args = p.parse_args(argv)
    return report_errors(f"experiments/{Path(__file__).name}", lambda: run(args),
                         interrupted="interrupted: finished stages are kept; rerun the same command to continue")


def run(args: argparse.Namespace) -> int:
    if not args.tables_only and not args.dataset.exists():  # the tables alone need only the scores
        raise CrgnavError(f"dataset {args.dataset} not found (toolkit build-dataset --preset standard)")
    if args.archive is not None and args.archive.resolve() == args.out.resolve():
        raise CrgnavError(f"--archive {args.archive} is --out itself: name a separate folder")
    agents = {row.agent for name in args.tables for row in TABLES[name][2]}
    unknown = sorted(set(args.rows or ()) - agents)
    if unknown:
        raise CrgnavError(f"--rows {' '.join(unknown)}: not a row of --tables {' '.join(args.tables)} "
                          f"(their rows: {', '.join(sorted(agents))})")
    campaign = Campaign(args.dataset, args.out, BUDGETS[args.budget], args.workers)
    started = time.perf_counter()
    all_seeds = sorted({int(p.name[4:]) for p in args.out.glob("seed*") if p.name[4:].isdigit()} | set(args.seeds))
    if not args.tables_only:
        for name in args.tables:
            for seed in args.seeds:
                for row in TABLES[name][2]:
                    if args.rows is not None and row.agent not in args.rows:
                        continue
                    campaign.evaluate(seed, row.agent, split=SPLITS.get(name, "test"))
                    write_tables(args.out, all_seeds, list(TABLES))
                    if args.archive is not None:
                        archive(args.out, args.archive)
    print(write_tables(args.out, all_seeds, list(TABLES), args.resamples))
    wall = (time.perf_counter() - started) / 60
    if not args.tables_only:  # the whole run, after its stages' lines
        append_jsonl(args.out / "campaign.jsonl", {"argv": sys.argv[1:], "minutes": round(wall, 2)})
        print(f"\nfinished in {wall:.1f} min; {args.out / 'tables.md'}")
    if args.archive is not None:
        archive(args.out, args.archive)
    return 0


if __name__ == "__main__":
    sys.exit(main())
