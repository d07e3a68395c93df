"""``toolkit quickstart``: the whole pipeline on one preset, ending in a results table.

    toolkit quickstart                      # smoke: about 5 minutes on a 2-core CPU
    toolkit quickstart --preset standard    # the CPU benchmark (hours)

Stages, each the ordinary command with its own checkpoints and logs, so a rerun skips what
is finished and resumes what was interrupted:

1. ``build-dataset``  -> ``datasets/build/PRESET.h5``
2. ``pretrain``       -> ``OUT/pretrain/`` (behaviour cloning on Dijkstra expert trajectories,
   then DAgger rounds on the states the policy itself visits)
3. ``finetune``       -> ``OUT/finetune/`` (A3C of the policy on the frozen pretrained model)
4. ``evaluate`` on the test rooms, actions sampled from each policy, several seeded runs:
   Random, the pretrained agent and the fine-tuned agent -> ``OUT/results.md`` and
   ``OUT/results.json``
5. ``visualize``      -> ``OUT/figures/``
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

from toolkit.cliconfig import add_dataclass_arguments, dataclass_from_args, option
from toolkit.errors import CrgnavError
from toolkit.models.registry import MODEL_LABELS, MODEL_NAMES

# Budgets per preset (docs/design.md, "The recipe", has the measurements behind them).
# Pretraining is behaviour cloning on expert trajectories followed by DAgger rounds; A3C then
# trains the policy (LSTM, actor, critic) alone, on top of the frozen pretrained extractor and
# behaviour-cloning head, at toolkit finetune's --lr after a 10-update value warm-up. smoke's
# budget keeps the whole quick start within 5 minutes on 2 cores (README.md; chosen on smoke's
# val rooms, docs/performance.md); its DAgger rounds train on the whole aggregate (a replay
# ratio above the aggregate's).
# standard's is toolkit pretrain's defaults (benchmarks/bench_recipe.py's "new" recipe).
BUDGETS = {
    "smoke": {"pretrain_episodes": 2000, "pretrain_epochs": 1, "dagger": 2, "dagger_episodes": 1000,
              "dagger_replay": 1000.0, "finetune_steps": 12000, "eval_every": 500, "runs": 3},
    "standard": {"pretrain_episodes": 6000, "pretrain_epochs": 1, "dagger": 4, "dagger_episodes": 2000,
                 "dagger_replay": 1.0, "finetune_steps": 40000, "eval_every": 1000, "runs": 3},
    "paper": {"pretrain_episodes": 20000, "pretrain_epochs": 3, "dagger": 6, "dagger_episodes": 8000,
              "dagger_replay": 1000.0, "finetune_steps": 2_000_000, "eval_every": 10000, "runs": 3},
}


@dataclass(frozen=True)
class QuickstartConfig:
    """Options of ``toolkit quickstart``; the budget fields left unset take the preset's
    (:data:`BUDGETS`)."""

    preset: str = option("smoke", choices=tuple(BUDGETS))
    """dataset preset"""
    out: str | None = option(None, path=True)
    """run folder (default runs/quickstart-PRESET); its config.toml records these options"""
    dataset: str | None = option(None, path=True)
    """dataset file (default datasets/build/PRESET.h5)"""
    model: str = option("crg-tsr", choices=MODEL_NAMES)
    """the model kind trained (toolkit pretrain --model): a built-in kind, an entry point or
    MODULE:CLASS of your own (docs/models.md)"""
    workers: int = option(default_factory=lambda: os.cpu_count() or 1, min=1)
    """processes for the build and A3C"""
    seed: int = option(0, min=0)
    """seed of every stage"""
    pretrain_episodes: int | None = option(None, min=1)
    """expert trajectories for pretraining"""
    pretrain_epochs: int | None = option(None, min=1)
    """pretraining epochs"""
    dagger: int | None = option(None, min=0)
    """DAgger rounds after the expert round"""
    dagger_episodes: int | None = option(None, min=1)
    """rollouts per DAgger round"""
    finetune_steps: int | None = option(None, min=1)
    """A3C environment steps"""
    finetune_lr: float | None = option(None, above=0.0)
    """A3C learning rate of the policy (default: toolkit finetune's --lr)"""
    runs: int | None = option(None, min=1)
    """sampled evaluation runs per agent"""
    figures: bool = True
    """draw the figures (toolkit visualize)"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(p, QuickstartConfig, required=())


def _stage(module, argv: list[str]) -> None:
    """Run one command (its module's ``add_arguments`` / ``run``, as ``toolkit NAME argv``
    would) and stop the quick start on its failure (its one error line is printed)."""
    from toolkit.cliconfig import OneLineParser
    from toolkit.errors import report_errors

    name = argv[0]
    print(f"\n== {name}: toolkit {' '.join(argv)}", flush=True)
    parser = OneLineParser(prog=f"toolkit {name}")
    module.add_arguments(parser)
    try:
        args = parser.parse_args(argv[1:])
    except SystemExit as exc:
        code = int(exc.code or 0)
    else:
        code = report_errors(f"toolkit {name}", lambda: int(module.run(args) or 0))
    if code != 0:
        raise CrgnavError(f"stage {name!r} failed (exit status {code}); fix it and rerun to continue")


def run(args: argparse.Namespace) -> int:
    from pretrain import train as pretrain_train
    from rl import train as rl_train
    from toolkit import visualize
    from toolkit.cliconfig import save_run_config
    from toolkit.models.registry import import_model_kind
    from toolkit.offline import build

    args = dataclass_from_args(QuickstartConfig, args)
    import_model_kind(args.model)  # every stage runs in this process: once named, every stage has it
    budget = dict(BUDGETS[args.preset])
    for key in budget:
        if getattr(args, key, None) is not None:
            budget[key] = getattr(args, key)
    out = Path(args.out or Path("runs") / f"quickstart-{args.preset}")
    dataset = Path(args.dataset or Path("datasets/build") / f"{args.preset}.h5")
    pre, fine, figures = out / "pretrain", out / "finetune", out / "figures"
    seed = str(args.seed)
    started = time.perf_counter()
    save_run_config(out, args, "toolkit quickstart")

    _stage(build, ["build-dataset", "--preset", args.preset, "--out", str(dataset),
                     "--workers", str(args.workers)])  # the longest stage: its progress bar shows
    if not (pre / "results.json").exists():
        _stage(pretrain_train, ["pretrain", "--dataset", str(dataset), "--out", str(pre), "--seed", seed,
                            "--model", args.model,
                            "--episodes", str(budget["pretrain_episodes"]),
                            "--epochs", str(budget["pretrain_epochs"]), "--dagger", str(budget["dagger"]),
                            "--dagger-episodes", str(budget["dagger_episodes"]),
                            "--dagger-replay", str(budget["dagger_replay"]),
                            *(["--resume"] if (pre / "last.pt").exists() else [])])
    if not (fine / "results.json").exists():
        _stage(rl_train, ["finetune", "--dataset", str(dataset), "--init", str(pre / "best.pt"),
                            "--out", str(fine), "--seed", seed, "--workers", str(args.workers),
                            "--steps", str(budget["finetune_steps"]), "--freeze-extractor",
                            "--value-warmup", "10",
                            *(["--lr", str(args.finetune_lr)] if args.finetune_lr is not None else []),
                            "--eval-every", str(budget["eval_every"]),
                            *(["--resume"] if (fine / "last.pt").exists() else [])])
    table = evaluate_all(dataset, out, {"Random": "random", "Pretrained (behaviour cloning + DAgger)": str(pre / "best.pt"),
                                        f"{MODEL_LABELS.get(args.model, args.model)} (pretrained + A3C)": str(fine / "best.pt")},
                         runs=budget["runs"], seed=args.seed)
    if args.figures:
        _stage(visualize, ["visualize", "--dataset", str(dataset), "--checkpoint", str(fine / "best.pt"),
                             "--agents", f"random,expert,{pre / 'best.pt'}", "--split", "test",
                             "--curves", f"pretrained + A3C={fine}", f"pretraining={pre}", "--seed", seed,
                             "--out", str(figures)])
    print("\n" + table)
    print(f"\nquickstart finished in {(time.perf_counter() - started) / 60:.1f} min: "
          f"{out / 'results.md'}, {out / 'results.json'}" + (f", {figures}/" if args.figures else ""))
    return 0


def evaluate_all(dataset: Path, out: Path, agents: dict[str, str], runs: int, seed: int) -> str:
    """Score each agent on the test split; write results.md (table) and results.json."""
    from toolkit.agents import load_agent
    from toolkit.evaluate import evaluate_agent
    from toolkit.io import atomic_path, write_json
    from toolkit.metrics import format_comparison
    from toolkit.offline.dataset import open_dataset
    from toolkit.provenance import provenance

    print("\n== evaluate: test split, " + ", ".join(agents), flush=True)
    ds = open_dataset(dataset, splits=("test",))
    rows, results = [], {}
    for name, spec in agents.items():
        agent = load_agent(spec, ds, seed)
        agg = evaluate_agent(ds, "test", agent, runs=runs, seed=seed)
        agg.pop("per_run", None)
        rows.append((name, agg))
        results[name] = {"agent": spec, "recipe_hash": getattr(agent, "recipe_hash", None), **agg}
    table = format_comparison(rows, title=f"Test split of {dataset.name}", extra=f"{runs} runs per agent.")
    with atomic_path(out / "results.md") as tmp:
        tmp.write_text(table + "\n")
    write_json(out / "results.json", {"dataset": str(dataset), "split": "test", "runs": runs, "agents": results,
                                      "provenance": provenance(ds, {name: spec for name, spec in agents.items()
                                                                    if spec not in ("random", "expert")})})
    return table
