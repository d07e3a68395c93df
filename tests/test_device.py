"""Device selection (``--device``) and precision per device; the CUDA paths skip without CUDA."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from toolkit import device as devmod
from toolkit.cli import main
from toolkit.device import autocast_dtype, resolve_device, to_device
from toolkit.errors import CrgnavError

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error for a missing GPU")


@pytest.fixture
def fake_gpus(monkeypatch):
    """torch as if it saw ``n`` CUDA devices (only device selection is exercised)."""

    def fake(n: int) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: n > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: n)

    return fake


def test_auto_is_the_cpu_without_cuda(fake_gpus):
    fake_gpus(0)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")


def test_auto_picks_cuda_when_present(fake_gpus):
    fake_gpus(2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("CUDA:1") == torch.device("cuda", 1)
    with pytest.raises(CrgnavError, match=r"sees 2 CUDA device\(s\), cuda:0 to cuda:1"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_a_gpu_is_one_clear_error(fake_gpus, spec):
    fake_gpus(0)
    with pytest.raises(CrgnavError, match=f"device '{spec}' is not available") as info:
        resolve_device(spec)
    assert "\n" not in str(info.value) and "--device cpu" in str(info.value)


@pytest.mark.parametrize("spec", ["gpu", "cuda:x", "cuda:-1", "mps", ""])
def test_malformed_devices_are_refused(spec):
    with pytest.raises(CrgnavError, match="unknown device"):
        resolve_device(spec)


def test_autocast_dtype_per_device(monkeypatch):
    monkeypatch.setattr(devmod, "cpu_has_amx_bf16", lambda: False)
    assert autocast_dtype("cpu", "fp32") is None
    assert autocast_dtype("cpu", "auto") is None
    assert autocast_dtype("cpu", "bf16") == torch.bfloat16
    monkeypatch.setattr(devmod, "cpu_has_amx_bf16", lambda: True)
    assert autocast_dtype("cpu", "auto") == torch.bfloat16
    assert autocast_dtype("cuda", "fp32") is None
    assert autocast_dtype("cuda", "bf16") == torch.bfloat16
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    assert autocast_dtype("cuda", "auto") == torch.bfloat16
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: False)
    assert autocast_dtype("cuda", "auto") == torch.float16  # pre-Ampere: fp16 with loss scaling
    scaler = devmod.grad_scaler(torch.device("cpu"), torch.bfloat16)
    assert not scaler.is_enabled()


def test_the_model_follows_the_table(synthetic, monkeypatch):
    from toolkit.models import ModelConfig, build_model

    monkeypatch.setattr(devmod, "cpu_has_amx_bf16", lambda: False)
    model = build_model(ModelConfig.for_dataset(synthetic, seq_len=2, layers=1, heads=2))
    assert model.autocast_dtype("cpu") is None and not model.uses_bf16("cpu")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: False)
    assert model.autocast_dtype("cuda") == torch.float16


def test_to_device_leaves_cpu_batches_alone(synthetic):
    from toolkit.models.inputs import gather

    obs = gather(synthetic, np.array([[0, 1]]), np.array([0]))
    assert to_device(obs, torch.device("cpu")) is obs


def test_a3c_workers_are_dealt_out_over_the_gpus(fake_gpus):
    from rl.worker import worker_devices

    fake_gpus(0)
    assert worker_devices("auto", 3) == ["cpu"] * 3
    fake_gpus(2)
    assert worker_devices("auto", 3) == ["cuda:0", "cuda:1", "cuda:0"]
    assert worker_devices("cuda", 2) == ["cuda:0", "cuda:1"]
    assert worker_devices("cuda:1", 2) == ["cuda:1"] * 2  # an explicit GPU takes them all
    assert worker_devices("auto", 2, local_rank=1) == ["cuda:1"] * 2  # under torchrun: the rank's GPU
    assert worker_devices("cpu", 2) == ["cpu"] * 2
    with pytest.raises(CrgnavError, match="cuda:2"):
        worker_devices("cuda:2", 1)


def test_a3c_precision_per_device(monkeypatch):
    from rl.update import device_precision

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: False)
    cuda = torch.device("cuda", 0)
    assert device_precision("auto", cuda) == "fp32"  # no fp16 without loss scaling in A3C's backward
    assert device_precision("bf16", cuda) == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    assert device_precision("auto", cuda) == "auto"
    assert device_precision("auto", torch.device("cpu")) == "auto"


@no_cuda
@pytest.mark.parametrize("verb", ["evaluate", "pretrain", "visualize", "build-dataset", "finetune"])
def test_cli_refuses_a_missing_gpu_in_one_line(verb, synthetic_dataset, tmp_path, capsys):
    argv = {
        "evaluate": ["evaluate", "--dataset", str(synthetic_dataset), "--agent", "random"],
        "pretrain": ["pretrain", "--dataset", str(synthetic_dataset), "--out", str(tmp_path / "p")],
        "visualize": ["visualize", "--dataset", str(synthetic_dataset), "--checkpoint", str(synthetic_dataset),
                      "--out", str(tmp_path / "v")],
        "build-dataset": ["build-dataset", "--preset", "smoke", "--out", str(tmp_path / "b.h5")],
        "finetune": ["finetune", "--dataset", str(synthetic_dataset), "--out", str(tmp_path / "f"), "--workers", "1"],
    }[verb]
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "device 'cuda' is not available" in err[0], err
    assert not any((tmp_path / name).exists() for name in ("p", "b.h5", "f"))


# ---------------------------------------------------------------------- CUDA (skipped without it)
@requires_cuda
def test_pretraining_on_cuda_matches_the_cpu(synthetic_dataset, tmp_path):
    from pretrain.train import PretrainConfig, pretrain

    base = dict(dataset=str(synthetic_dataset), seq_len=2, layers=1, heads=2, episodes=12, val_episodes=6,
                epochs=1, batch_size=16, dagger=1, dagger_episodes=8, precision="fp32", val_sr=False)
    cpu = pretrain(PretrainConfig(out=str(tmp_path / "cpu"), device="cpu", **base), progress=False)
    gpu = pretrain(PretrainConfig(out=str(tmp_path / "gpu"), device="cuda", **base), progress=False)
    assert gpu["device"] == "cuda:0" and cpu["device"] == "cpu"
    assert gpu["final"]["train_loss"] == pytest.approx(cpu["final"]["train_loss"], rel=1e-3)
    # bf16/fp16 autocast on the GPU trains too
    amp = pretrain(PretrainConfig(out=str(tmp_path / "amp"), device="cuda", **{**base, "precision": "auto"}),
                   progress=False)
    assert np.isfinite(amp["final"]["train_loss"])


@requires_cuda
def test_agents_act_the_same_on_cuda(synthetic_dataset, tmp_path):
    from pretrain.train import PretrainConfig, pretrain
    from toolkit.evaluate import evaluate_agent

    pretrain(PretrainConfig(dataset=str(synthetic_dataset), out=str(tmp_path / "r"), seq_len=2, layers=1, heads=2,
                            episodes=12, val_episodes=6, epochs=1, batch_size=16, dagger=0, precision="fp32",
                            val_sr=False, device="cpu"), progress=False)
    ckpt = str(tmp_path / "r" / "best.pt")
    on = {d: evaluate_agent(synthetic_dataset, "val", ckpt, acting="greedy", device=torch.device(d))
          for d in ("cpu", "cuda")}
    assert on["cuda"]["overall"]["sr"] == pytest.approx(on["cpu"]["overall"]["sr"])


@requires_cuda
def test_backbone_on_cuda_matches_the_cpu():
    from toolkit.offline.perception import Backbone

    rgb = np.random.default_rng(0).integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    l3c, l4c = Backbone("random", 0, "cpu")(rgb)
    l3g, l4g = Backbone("random", 0, "cuda:0")(rgb)
    np.testing.assert_allclose(l3g, l3c, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(l4g, l4c, rtol=1e-3, atol=1e-3)


def _on(rollouts, device):
    """Rollouts with their tensors (LSTM states, representations) on ``device``."""
    import dataclasses

    return [dataclasses.replace(r, reps=r.reps.to(device),
                                state=None if r.state is None else tuple(t.to(device) for t in r.state))
            for r in rollouts]


@requires_cuda
@pytest.mark.parametrize("fast", [True, False])
def test_a3c_update_on_cuda_matches_the_cpu(synthetic_dataset, fast):
    """One A3C update of the same rollouts by a CPU and a CUDA worker: the same loss and flat
    gradient (fp32, up to float summation order), handed to the host Adam."""
    from rl.config import FinetuneConfig
    from rl.rollout import VecActor
    from rl.shared_adam import FlatParameters, SharedAdam
    from rl.update import LocalModels, update
    from toolkit.env import OfflineNavEnv
    from toolkit.models import ModelConfig, build_model
    from toolkit.offline.dataset import open_dataset

    ds = open_dataset(synthetic_dataset, splits=("train", "val"))
    cfg = ModelConfig.for_dataset(ds, hidden=32, d_model=32, ffn_dim=32, bc_hidden=32, precision="fp32")
    fcfg = FinetuneConfig(dataset="x", extractor_chunk=3)
    optimizers = [SharedAdam(FlatParameters(build_model(cfg, seed=0), share=True), lr=1e-3).share_memory()
                  for _ in range(2)]
    cpu = LocalModels(cfg, "fp32", "fp32", fast=fast)
    gpu = LocalModels(cfg, "fp32", "fp32", fast=fast, device=torch.device("cuda", 0))
    assert gpu.flat.data.is_cuda and not optimizers[1].flat.is_cuda
    envs = [OfflineNavEnv(ds, "train", copy_observations=False) for _ in range(2)]
    actor = VecActor(cpu.act, ds, envs, seed=3)
    for _ in range(2):
        cpu.sync(optimizers[0].flat.detach())
        gpu.sync(optimizers[1].flat.detach())
        rollouts, _ = actor.rollout(5)
        want = update(cpu, optimizers[0], ds, rollouts, fcfg)
        got = update(gpu, optimizers[1], ds, _on(rollouts, gpu.device), fcfg)
        assert got["loss"] == pytest.approx(want["loss"], rel=1e-4)
        torch.testing.assert_close(gpu.flat.grad.cpu(), cpu.flat.grad, rtol=1e-3, atol=1e-5)
        torch.testing.assert_close(optimizers[1].flat.detach(), optimizers[0].flat.detach(), rtol=1e-3, atol=1e-5)


@requires_cuda
def test_finetune_on_cuda(synthetic_dataset, tmp_path):
    import json

    out = tmp_path / "ft"
    rc = main(["finetune", "--dataset", str(synthetic_dataset), "--out", str(out), "--workers", "1",
               "--episodes", "6", "--eval-every", "3", "--eval-episodes", "4", "--device", "cuda"])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    assert results["devices"] == ["cuda:0"] and results["episodes"] >= 6
