"""--config FILE: flags > file > defaults, the saved config.toml round trip, bad files."""

from __future__ import annotations

import dataclasses
import math

import pytest

from pretrain.train import PretrainConfig
from rl.train import FinetuneConfig
from toolkit.cli import build_parser, main
from toolkit.cliconfig import config_toml, dataclass_from_args, read_config, save_run_config
from toolkit.errors import CrgnavError

STAGES = {"pretrain": PretrainConfig, "finetune": FinetuneConfig}
# flags that move many fields off their defaults: floats that need repr's precision, None
# fields set, bools both ways, choices, a string with characters TOML must escape
FLAGS = {
    "pretrain": ["--dataset", 'd "x"\\y.h5', "--lr", "1.2345678901234567e-05", "--no-crg", "--dagger", "0",
                 "--loss", "expert", "--goal-weight", "0.3", "--seq-len", "3", "--force",
                 "--model", "we", "--model-option", "channels=8"],
    "finetune": ["--dataset", "smoke.h5", "--init", "runs/p/best.pt", "--seq-len", "2", "--no-spatial",
                 "--lr", "3e-05", "--gamma", "0.95", "--workers", "3", "--acting", "greedy", "--freeze-extractor",
                 "--model", "my_models.nav:Net", "--model-option", "width=8", "--model-option", 'name=a "b"'],
}


def _config(stage: str, argv: list[str]):
    args = build_parser(stage).parse_args([stage, *argv])
    return dataclass_from_args(STAGES[stage], args)


@pytest.mark.parametrize("stage", STAGES)
def test_saved_config_reproduces_the_resolved_config(stage, tmp_path):
    cfg = _config(stage, FLAGS[stage])
    path = save_run_config(tmp_path / "run", cfg, f"toolkit {stage}")
    assert path.name == "config.toml"
    again = _config(stage, ["--config", str(path)])
    assert again == cfg  # every field, exactly (floats by repr, None as the default)
    # and its own saved config is the same text
    assert config_toml(again, f"toolkit {stage}") == path.read_text()


@pytest.mark.parametrize("stage", STAGES)
def test_flags_override_the_file_and_the_file_overrides_defaults(stage, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('dataset = "from-file.h5"\nseed = 7\nlr = 0.5\n')
    cfg = _config(stage, ["--config", str(path), "--seed", "3"])
    assert cfg.dataset == "from-file.h5" and cfg.seed == 3 and cfg.lr == 0.5
    default = STAGES[stage](dataset="from-file.h5")
    diff = {f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(default, f.name)}
    assert diff == {"seed", "lr"}
    # a switch given on the command line beats the file's value
    path.write_text('dataset = "x.h5"\nresume = false\n')
    assert _config(stage, ["--config", str(path), "--resume"]).resume is True


def test_floats_and_strings_survive_the_file(tmp_path):
    cfg = dataclasses.replace(_config("pretrain", ["--dataset", "ü/\t\"q\".h5"]), lr=math.pi / 3e7, goal_weight=1e300)
    path = save_run_config(tmp_path, cfg)
    assert PretrainConfig(**read_config(path, PretrainConfig)) == cfg


@pytest.mark.parametrize("text,message", [
    ('dataset = "x.h5"\nlearning_rate = 1.0\n', "unknown keys learning_rate"),
    ('dataset = "x.h5"\nseed = "0"\n', "seed must be int"),
    ('dataset = "x.h5"\nseed = true\n', "seed must be int"),
    ('dataset = "x.h5"\nmodel = "transformer"\n', "model must be one of"),
    ("dataset = \n", "not valid TOML"),
    ("seed = 1\n", "--dataset is required"),
])
def test_bad_files_are_one_error_line(text, message, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["pretrain", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_missing_file_and_missing_dataset(tmp_path, capsys):
    assert main(["pretrain", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(CrgnavError, match="--dataset is required"):
        _config("finetune", [])
