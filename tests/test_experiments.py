"""experiments/paper_tables.py: the aggregation over seeds, a real (tiny) campaign, bad input."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import paper_tables  # noqa: E402


def _score(path: Path, sr: float, spl: float, recipe: str | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    run = {"sr": sr, "spl": spl, "sr_l5": sr / 2, "spl_l5": spl / 2, "episodes": 10, "episodes_l5": 4}
    path.write_text(json.dumps({"per_run": [run], "overall": run, "provenance": {"recipe_hash": recipe}}))


def test_tables_average_over_the_seeds_that_finished(tmp_path):
    for seed, (sr, acc) in enumerate([(0.2, 0.5), (0.4, 0.7)]):
        _score(tmp_path / f"seed{seed}" / "eval" / "bc-full.json", sr, sr / 2)
        pre = tmp_path / f"seed{seed}" / "pretrain" / "full"
        pre.mkdir(parents=True)
        (pre / "results.json").write_text(json.dumps({"best": {"val_accuracy": acc}}))
    _score(tmp_path / "seed0" / "eval" / "random.json", 0.05, 0.01)
    random = json.loads((tmp_path / "seed0" / "eval" / "random.json").read_text())
    random["failures"] = {"success": 0.05, "done_not_goal": 0.9, "done_target_out_of_view": 0.5, "timeout": 0.05,
                          "looping": 0.0, "failures_target_seen": None}
    (tmp_path / "seed0" / "eval" / "random.json").write_text(json.dumps(random))
    _score(tmp_path / "seed0" / "eval" / "bc-full-greedy.json", 0.1, 0.05)  # greedy: its own column
    text = paper_tables.write_tables(tmp_path, [0, 1], list(paper_tables.TABLES))
    data = json.loads((tmp_path / "tables.json").read_text())
    full = data["seq_len"]["L = 4"]
    assert full["seeds"] == 2 and full["sr"] == pytest.approx(0.3)
    assert full["sr_std"] == pytest.approx(0.1414, abs=1e-3)  # sample std of 0.2 and 0.4
    assert full["val_accuracy"] == pytest.approx(0.6)
    assert data["main"]["Random"]["seeds"] == 1 and "val_accuracy" not in data["main"]["Random"]
    assert data["seq_len"]["L = 8"] == {"agent": "bc:L8"}  # not run: no numbers
    assert full["sr_greedy"] == pytest.approx(0.1) and "sr_greedy" not in data["main"]["Random"]
    # files without per-episode records: the means alone, no interval, no paired difference
    assert "intervals" not in full and "no per-episode records" in full["interval_note"]
    assert "| L = 4 | 2 | 30.0 | - | 0.150 | 15.0 | 0.075 | - | - | - | 10.0 | 0.600(0.141) | 80.0 / 0.456 |" in text
    assert "| L = 8 | 0 |" + " - |" * 10 + " 78.0 / 0.451 |" in text  # not run: the paper's number only
    assert "| Random | 5.0 | 90.0 | 50.0 | 5.0 | 0.0 | - |" in text  # how the main rows' episodes ended
    # the components table carries the check marks of the paper's Table 3
    assert "| full CRG-TSR | ✓ | ✓ | ✓ | ✓ | 2 |" in text


def _evaluated(out: Path, seed: int, agent: str, dataset_path, dataset, spec: str) -> None:
    """A real ``toolkit evaluate --json`` file of ``spec`` (random or expert) on the test split,
    filed as ``agent``'s score of ``seed``."""
    from toolkit.agents import load_agent
    from toolkit.evaluate import evaluate_agent, json_payload
    from toolkit.io import write_json

    res = evaluate_agent(dataset, "test", load_agent(spec, dataset, seed), runs=1, seed=seed, resamples=0)
    path = paper_tables.eval_path(out, seed, agent)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, json_payload(res, agent=spec, dataset_path=dataset_path, dataset=dataset, split="test",
                                  seed=seed))


def test_rows_carry_intervals_and_the_paired_difference_from_the_reference(synthetic_dataset, synthetic, tmp_path):
    for seed in (0, 1):  # the reference (L = 4) plays as the expert, L = 8 as the random agent
        _evaluated(tmp_path, seed, "bc:full", synthetic_dataset, synthetic, "expert")
        _evaluated(tmp_path, seed, "bc:L8", synthetic_dataset, synthetic, "random")
    text = paper_tables.write_tables(tmp_path, [0, 1], ["seq_len"], resamples=300)
    data = json.loads((tmp_path / "tables.json").read_text())["seq_len"]
    full, l8 = data["L = 4"], data["L = 8"]
    assert full["intervals"]["sr"] == {"mean": 1.0, "low": 1.0, "high": 1.0, "per_seed": [1.0, 1.0]}
    sr = l8["intervals"]["sr"]
    assert sr["low"] <= sr["mean"] <= sr["high"] < 1.0 and len(sr["per_seed"]) == 2
    diff = l8["vs_reference"]["sr"]
    assert l8["vs_reference"]["reference"] == "bc:full" and "vs_reference" not in full
    assert diff["difference"] == pytest.approx(sr["mean"] - 1.0) and diff["low"] <= diff["difference"] <= diff["high"] < 0
    assert diff["p_value"] < 0.05 and 0 <= l8["soft_spl"] <= 1 and l8["dts"] > 0 == full["dts"]
    assert "| L = 4 | 2 | 100.0 [100.0, 100.0] | 100.0 / 100.0 |" in text
    assert f"{100 * diff['difference']:+.1f} [{100 * diff['low']:+.1f}, {100 * diff['high']:+.1f}], p" in text
    assert "| L = 1 | 0 |" in text and "SR - L = 4 [95% CI], p" in text


def test_the_switches_table_reads_the_val_split_only(synthetic_dataset, synthetic, tmp_path):
    _evaluated(tmp_path, 0, "bc:full", synthetic_dataset, synthetic, "expert")  # a test score: not this table's
    text = paper_tables.write_tables(tmp_path, [0], ["switches"], resamples=100)
    assert "(behaviour-cloning agents) (val split)" in text and "| the recipe" in text
    assert json.loads((tmp_path / "tables.json").read_text())["switches"]["without the goal head"] == {
        "agent": "bc:no-goal-head"}
    assert "| 0 |" in text.split("| the recipe")[1].splitlines()[0]  # no val score yet: nothing shown
    assert paper_tables.eval_path(tmp_path, 0, "bc:full", split="val").name == "bc-full-val.json"


def test_a_row_carries_its_seeds_recipe_hashes_and_warns_when_they_differ(tmp_path):
    one, two = "0123456789abcdef", "fedcba9876543210"
    for seed, recipe in enumerate([one, one, two]):
        _score(tmp_path / f"seed{seed}" / "eval" / "bc-full.json", 0.5, 0.3, recipe)
    for seed in (0, 1):
        _score(tmp_path / f"seed{seed}" / "eval" / "bc-L8.json", 0.5, 0.3, one)
    _score(tmp_path / "seed0" / "eval" / "random.json", 0.05, 0.01)
    text = paper_tables.write_tables(tmp_path, [0, 1, 2], list(paper_tables.TABLES))
    data = json.loads((tmp_path / "tables.json").read_text())
    assert data["seq_len"]["L = 8"]["recipe_hashes"] == [one] and "recipe_warning" not in data["seq_len"]["L = 8"]
    full = data["seq_len"]["L = 4"]
    assert full["recipe_hashes"] == [one, two] and "3 seeds come from 2 different recipes" in full["recipe_warning"]
    assert data["main"]["Random"]["recipe_hashes"] == [] and "recipe_warning" not in data["main"]["Random"]
    assert f'Warning: row "L = 4": its 3 seeds come from 2 different recipes ({one}, {two})' in text
    assert 'row "L = 8"' not in text


def test_a_tiny_campaign_runs_a_table_and_skips_it_when_rerun(smoke_dataset, tmp_path, capsys):
    out, kept = tmp_path / "runs", tmp_path / "kept"
    argv = ["--dataset", str(smoke_dataset), "--out", str(out), "--seeds", "0",
            "--tables", "graph", "--budget", "tiny", "--archive", str(kept)]
    assert paper_tables.main(argv) == 0
    data = json.loads((out / "tables.json").read_text())
    for label, row in data["graph"].items():
        assert row["seeds"] == 1 and 0.0 <= row["sr"] <= 1.0 and 0.0 <= row["val_accuracy"] <= 1.0
        assert row["intervals"]["sr"]["low"] <= row["sr"] <= row["intervals"]["sr"]["high"]
        assert ("vs_reference" in row) == (label != "CRG (learned E1, E2)")  # every row against the learned CRG
    assert (out / "seed0" / "pretrain" / "graph-recurrent" / "best.pt").exists()
    log = [json.loads(line) for line in (out / "campaign.jsonl").read_text().splitlines()]
    stages = {entry["stage"] for entry in log if "stage" in entry}  # wall time kept stage by stage
    assert "pretrain graph-recurrent seed 0" in stages and "evaluate bc:full seed 0" in stages
    capsys.readouterr()
    assert paper_tables.main(argv) == 0  # everything finished: nothing is trained again
    assert "== pretrain" not in capsys.readouterr().out
    # the archive: the scores, training summaries and stage log, no checkpoint; the tables come
    # back from it alone, without the dataset
    assert (kept / "campaign.jsonl").read_bytes() == (out / "campaign.jsonl").read_bytes()
    assert (kept / "seed0" / "eval" / "bc-graph-recurrent.json").exists()
    assert (kept / "seed0" / "pretrain" / "graph-recurrent" / "results.json").exists()
    assert not list(kept.rglob("*.pt"))
    assert paper_tables.main(["--dataset", str(tmp_path / "gone.h5"), "--out", str(kept), "--tables-only"]) == 0
    again = json.loads((kept / "tables.json").read_text())["graph"]
    assert {k: (r["sr"], r["intervals"], r["val_accuracy"]) for k, r in again.items()} == {
        k: (r["sr"], r["intervals"], r["val_accuracy"]) for k, r in data["graph"].items()}
    assert paper_tables.main(argv[:-1] + [str(out)]) == 2  # the archive may not be --out itself


def test_rows_limits_the_run_to_the_named_agents_and_refuses_a_foreign_one(smoke_dataset, tmp_path, capsys):
    out = tmp_path / "runs"
    argv = ["--dataset", str(smoke_dataset), "--out", str(out), "--seeds", "0", "--tables", "main",
            "--budget", "tiny"]
    assert paper_tables.main(argv + ["--rows", "random"]) == 0
    assert [p.name for p in (out / "seed0" / "eval").iterdir()] == ["random.json"]  # nothing else scored
    assert not (out / "seed0" / "pretrain").exists() and not (out / "seed0" / "finetune").exists()
    capsys.readouterr()
    assert paper_tables.main(argv + ["--rows", "bc:graph-distance"]) == 2  # a row of another table
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bc:graph-distance" in err[0] and "not a row of --tables main" in err[0]


def test_a_missing_dataset_is_one_line_and_status_2(tmp_path, capsys):
    assert paper_tables.main(["--dataset", str(tmp_path / "nope.h5"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not found" in err[0]


def test_room_scale_report_has_a_row_per_rooms_model_and_training(synthetic_dataset, tmp_path):
    import shutil

    import room_scale

    small, big = tmp_path / "standard-a.h5", tmp_path / "standard-b.h5"
    shutil.copy(synthetic_dataset, small)
    shutil.copy(synthetic_dataset, big)
    out = tmp_path / "study"
    for dataset, sr in ((small, 0.3), (big, 0.5)):
        _score(out / dataset.stem / "seed0" / "eval" / "bc-full.json", sr, sr / 2)
        _score(out / dataset.stem / "seed0" / "eval" / "bc-detection.json", sr - 0.1, sr / 3)
    _score(out / big.stem / "seed0" / "eval" / "a3c-full.json", 0.6, 0.4)  # A3C only on the bigger one
    (out / big.stem / "campaign.jsonl").write_text(
        json.dumps({"stage": "pretrain full seed 0", "minutes": 12.5, "exit": 0}) + "\n"
        + json.dumps({"stage": "finetune full seed 0", "minutes": 3.5, "exit": 0}) + "\n")
    # a run without a campaign entry: its minutes from its own log's time stamps
    _score(out / small.stem / "seed0" / "eval" / "a3c-full.json", 0.55, 0.35)
    ft = out / small.stem / "seed0" / "finetune" / "full"
    ft.mkdir(parents=True)
    (ft / "log.jsonl").write_text(json.dumps({"kind": "val", "time": 1000.0}) + "\n"
                                  + json.dumps({"kind": "train", "time": 1120.0}) + "\n")
    rows = room_scale.collect(out, [small, big], ["full", "detection"], 0)
    room_scale.write_report(out, rows)
    rooms = room_scale.train_rooms(small)
    assert [(r["job"], r["training"], r["sr"]) for r in rows] == [
        ("detection", "BC + DAgger", pytest.approx(0.2)), ("detection", "BC + DAgger", pytest.approx(0.4)),
        ("full", "BC + DAgger", 0.3), ("full", "BC + DAgger", 0.5), ("full", "+ A3C", 0.55), ("full", "+ A3C", 0.6)]
    assert rows[4]["train_minutes"] == pytest.approx(2.0)
    assert rooms > 0 and all(r["train_rooms"] == rooms for r in rows)
    text = (out / "room_scale.md").read_text()
    assert f"| {rooms} | CRG-TSR | + A3C | 60.0 (0.0) | 0.400 (0.000) | 30.0 | 0.200 | 3.5 | - |" in text
    assert f"| {rooms} | CRG-TSR | BC + DAgger | 50.0 (0.0) | 0.250 (0.000) | 25.0 | 0.125 | 12.5 | - |" in text
    assert json.loads((out / "room_scale.json").read_text()) == json.loads(json.dumps(rows))
    assert (out / "room_scale.png").stat().st_size > 0
