"""Forward and forward+backward samples/s of the navigation models on the CPU.

A sample is one window of L frames -> one output step (represent + policy + action head).
Run: python benchmarks/bench_models.py [--threads 2] [--repeats 7]
Each figure is the best of ``--repeats`` timed rounds (this VM's timings are noisy).
Also prints the per-module split of the full model's forward+backward (``--split``, on by
default): each stage timed alone on detached inputs, best of ``--repeats``.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from toolkit.models import ModelConfig, Observations, build_model
from toolkit.models.extractor import N, node_features, windows


def synthetic(batch: int, frames: int, cfg: ModelConfig) -> Observations:
    g = torch.Generator().manual_seed(0)
    return Observations(
        features=torch.randn(batch, frames, cfg.feature_channels, *cfg.feature_hw, generator=g).relu(),
        nodes=torch.rand(batch, frames, 22, 7, generator=g),
        appearance=torch.randn(batch, frames, 22, cfg.appearance_dim, generator=g).relu(),
        present=torch.rand(batch, frames, 22, generator=g) < 0.3,
        valid=torch.ones(batch, frames, dtype=torch.bool),
        target=torch.randint(0, 22, (batch,), generator=g),
    )


def measure(cfg: ModelConfig, batch: int, steps: int, backward: bool, repeats: int) -> float:
    model = build_model(cfg, seed=0)
    obs = synthetic(batch, steps + cfg.seq_len - 1, cfg)
    prev = torch.randint(0, 7, (batch, steps))

    def once() -> None:
        with torch.set_grad_enabled(backward):
            rep = model.represent(obs)
            logits, value, _ = model.policy(rep, prev, obs.target)
            bc = model.action_head(rep, obs.target)
            if backward:
                model.zero_grad(set_to_none=True)
                (logits.logsumexp(-1).mean() + value.square().mean() + bc.logsumexp(-1).mean()).backward()

    for _ in range(2):
        once()
    inner = max(1, 64 // batch)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            once()
        best = min(best, (time.perf_counter() - t0) / inner)
    return batch * steps / best


def module_split(cfg: ModelConfig, batch: int, repeats: int) -> dict[str, float]:
    """Milliseconds of forward+backward per stage of CRG-TSR (T = 1), each on detached inputs."""
    model = build_model(cfg, seed=0)
    ex, length, d = model.extractor, cfg.seq_len, cfg.d_model
    obs = synthetic(batch, length, cfg)
    b, t = batch, 1

    def timed(fn, *inputs) -> float:
        best = float("inf")
        for i in range(repeats + 2):
            leaves = [x.detach().requires_grad_() for x in inputs]
            t0 = time.perf_counter()
            with model._precision(torch.device("cpu")):
                out = fn(*leaves)
            out.float().square().mean().backward()
            if i >= 2:
                best = min(best, time.perf_counter() - t0)
        return best * 1e3

    x = node_features(obs)
    with torch.no_grad(), model._precision(torch.device("cpu")):
        z, adj, adj_cur = ex.graph(x, obs)
    km = windows(obs.valid, length).clone()
    km[..., -1] = True

    def temporal(z):
        h = z + ex.temporal_pos[:, None, :]
        for layer in ex.temporal:
            h, _ = layer(h, km, adj, False)
        return h

    def spatial(h, z):
        memory = h.permute(0, 1, 3, 2, 4).reshape(b * t * N, length, d)
        mask = km[:, :, None, :].expand(b, t, N, length).reshape(b * t * N, length)
        hs = z[:, :, -1] + ex.node_pos
        for layer in ex.spatial:
            hs, _ = layer(hs, memory, mask, adj_cur, False)
        return hs

    x_cur = x[:, length - 1 :]

    def tokens(hs):
        fa = x_cur[..., 8:] if adj_cur is None else adj_cur @ x_cur[..., 8:]
        return ex.token_mlp(torch.cat([F.relu(fa), x_cur[..., :8], hs], -1))

    feats = obs.features[:, length - 1 :]

    def region(tok):
        img = ex.input_proj(feats.flatten(3).transpose(-1, -2).reshape(b * t, cfg.num_tokens, -1)) + ex.image_pos
        for layer in ex.region:
            img, _, _ = layer(img, tok.reshape(b * t, N, d), False)
        return img

    with torch.no_grad(), model._precision(torch.device("cpu")):
        h = temporal(z).float()
        hs = spatial(h, z).float()
        tok = tokens(hs).float()
        rep = model.represent(obs)
    prev = torch.randint(0, 7, (batch, 1))
    return {
        "graph": timed(lambda x: ex.graph(x, obs)[0], x),
        "temporal": timed(temporal, z.float()),
        "spatial": timed(spatial, h, z.float()),
        "tokens": timed(tokens, hs),
        "region": timed(region, tok),
        "policy": timed(lambda r: model.policy_net(r, prev, obs.target, None)[0], rep),
        "bc_head": timed(lambda r: model.bc_head(r, obs.target), rep),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=1, help="output steps T per sequence")
    parser.add_argument("--hw", type=int, nargs=2, default=None, help="feature map h w (default: 2 2 and 4 4)")
    parser.add_argument("--no-split", dest="split", action="store_false", help="skip the per-module split")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for hw in [tuple(args.hw)] if args.hw else [(2, 2), (4, 4)]:
        dims = dict(feature_channels=512, feature_hw=hw, appearance_dim=256)
        rows = [
            ("CRG-TSR fp32", ModelConfig(precision="fp32", **dims)),
            ("CRG-TSR bf16", ModelConfig(precision="bf16", **dims)),
            ("CRG-TSR auto", ModelConfig(**dims)),
            ("Baseline fp32", ModelConfig(variant="baseline", precision="fp32", **dims)),
            ("Baseline auto", ModelConfig(variant="baseline", **dims)),
        ]
        print(f"map 512x{hw[0]}x{hw[1]} threads={args.threads} T={args.steps} (samples/s, best of {args.repeats})")
        print(f"{'model':<16}{'fwd b1':>10}{'fwd b64':>10}{'f+b b1':>10}{'f+b b64':>10}")
        for name, cfg in rows:
            figs = [measure(cfg, b, args.steps, bw, args.repeats) for bw in (False, True) for b in (1, 64)]
            print(f"{name:<16}" + "".join(f"{f:>10.0f}" for f in figs))
        if args.split:
            for name, cfg in rows[:3:2]:
                split = module_split(cfg, 64, args.repeats)
                total = sum(split.values())
                parts = "  ".join(f"{k} {v:.1f}" for k, v in split.items())
                print(f"  split f+b b64 ms, {name}: {parts}  (sum {total:.1f})")


if __name__ == "__main__":
    main()
