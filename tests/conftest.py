"""Shared fixtures: ``synthetic_dataset``, a tiny hand-made dataset (:mod:`toolkit.testing`),
and ``smoke_dataset``, the real smoke preset built by the real builder; shared helpers
(small models, checkpoints, recipes) are in :mod:`toolkit.testing`.

The slow tier is marked where the time goes: a test that uses a fixture of
:data:`SLOW_FIXTURES` (a real build, a training run) is slow without a marker of its own;
``@pytest.mark.slow`` on a test is for a test that is slow by itself."""

from __future__ import annotations

from pathlib import Path

import pytest

from toolkit.testing import write_synthetic_dataset


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    """Path of the synthetic dataset (6 grid scenes: 2 train, 2 val, 2 test; C=8, 2x2 maps)."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "synthetic.h5")


@pytest.fixture(scope="session")
def synthetic(synthetic_dataset):
    """The synthetic dataset loaded in memory (all splits)."""
    from toolkit.offline.dataset import open_dataset

    return open_dataset(synthetic_dataset)


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory) -> Path:
    """The real ``smoke`` preset, built once per test session (about a minute on 2 cores)."""
    from toolkit.offline.build import build_dataset
    from toolkit.offline.presets import load_preset

    out = tmp_path_factory.mktemp("smoke") / "smoke.h5"
    build_dataset(load_preset("smoke"), out, workers=2, progress=False)
    return out


@pytest.fixture
def cheap_detector(monkeypatch):
    """The learned detector's training made cheap enough for the test tier (one room, few
    frames and epochs), for builds of ``toolkit.testing.tiny_learned_recipe``; the module
    ``toolkit.offline.detector``."""
    from toolkit.offline import detector

    monkeypatch.setattr(detector, "TRAIN_ROOMS", 1)
    monkeypatch.setattr(detector, "TRAIN_FRAMES", 100)
    monkeypatch.setattr(detector, "TRAIN_EPOCHS", 10)
    monkeypatch.setattr(detector, "BATCH_SIZE", 8)
    return detector


# fixtures that build with PyBullet or train: every test that uses one is in the slow tier
SLOW_FIXTURES = frozenset({"smoke_dataset", "tiny", "recipe_and_single", "room", "run_dir"})


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


# Datasets every split-level correctness test (e.g. the expert scoring 1/1) must pass on; the
# smoke build (a minute on 2 cores) belongs to the slow tier.
EVAL_DATASET_FIXTURES = ["synthetic_dataset", pytest.param("smoke_dataset", marks=pytest.mark.slow)]  # via getfixturevalue


@pytest.fixture(params=EVAL_DATASET_FIXTURES)
def eval_dataset(request) -> Path:
    """Each dataset file that evaluation tests run on (parametrized over EVAL_DATASET_FIXTURES)."""
    return request.getfixturevalue(request.param)
