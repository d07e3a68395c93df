"""Contract tests of toolkit.models: shapes for every switch, masking, gradients, determinism."""

from __future__ import annotations

import copy
import dataclasses
import itertools

import pytest
import torch

from toolkit.constants import NUM_ACTIONS
from toolkit.errors import CrgnavError
from toolkit.models import ModelConfig, Observations, build_model
from toolkit.models.layers import StackedLSTM, _Recurrence

# small data dimensions keep the suite fast; the architecture is the paper's
SMALL = dict(feature_channels=16, feature_hw=(2, 3), appearance_dim=8, hidden=32, d_model=32,
             ffn_dim=32, bc_hidden=32, precision="fp32")


def make_obs(cfg: ModelConfig, batch: int = 2, steps: int = 1, seed: int = 0, pad: int = 0) -> Observations:
    g = torch.Generator().manual_seed(seed)
    frames = steps + cfg.seq_len - 1
    present = torch.rand(batch, frames, 22, generator=g) < 0.5
    valid = torch.ones(batch, frames, dtype=torch.bool)
    valid[:, :pad] = False
    present &= valid[..., None]
    m = present[..., None].float()
    return Observations(
        features=torch.randn(batch, frames, cfg.feature_channels, *cfg.feature_hw, generator=g),
        nodes=torch.rand(batch, frames, 22, 7, generator=g) * m,
        appearance=torch.randn(batch, frames, 22, cfg.appearance_dim, generator=g) * m,
        present=present,
        valid=valid,
        target=torch.randint(0, 22, (batch,), generator=g),
    )


def cfg_of(**kw) -> ModelConfig:
    return ModelConfig(**{**SMALL, **kw})


SWITCHES = [dict(crg=c, temporal=t, spatial=s, region=r) for c, t, s, r in itertools.product([True, False], repeat=4)]
VARIANTS = (
    SWITCHES
    + [dict(graph=g) for g in ("distance", "attention", "recurrent")]
    + [dict(variant="baseline"), dict(seq_len=1), dict(seq_len=6), dict(heads=1, layers=1),
       dict(heads=8, layers=3), dict(gcn_order=2), dict(region_causal=True)]
)


@pytest.mark.parametrize("kw", VARIANTS, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_shapes(kw):
    cfg = cfg_of(**kw)
    model = build_model(cfg, seed=0)
    b, t = 2, 3
    obs = make_obs(cfg, b, t)
    rep, maps = model.represent(obs, return_maps=True)
    assert rep.shape == (b, t, model.rep_dim)
    assert torch.isfinite(rep).all()
    prev = torch.randint(0, NUM_ACTIONS + 1, (b, t))
    logits, value, (h, c) = model.policy(rep, prev, obs.target, None)
    assert logits.shape == (b, t, NUM_ACTIONS) and value.shape == (b, t)
    assert h.shape == c.shape == (cfg.lstm_layers, b, cfg.hidden)
    assert model.action_head(rep, obs.target).shape == (b, t, NUM_ACTIONS)
    if cfg.variant == "baseline":
        assert maps == {}
        return
    length, hw = cfg.seq_len, cfg.num_tokens
    if cfg.graph == "crg":
        assert maps["adjacency"].shape == (22, 22)
    else:
        assert maps["adjacency"].shape == (b, t, 22, 22)
    assert ("temporal" in maps) == cfg.temporal and ("spatial" in maps) == cfg.spatial
    assert ("region" in maps) == cfg.region
    if cfg.temporal:
        assert maps["temporal"].shape == (b, t, 22, cfg.heads, length, length)
    if cfg.spatial:
        assert maps["spatial"].shape == (b, t, 22, cfg.heads, length)
    if cfg.region:
        assert maps["region"].shape == (b, t, cfg.heads, hw, 22)
        assert maps["region_self"].shape == (b, t, cfg.heads, hw, hw)
        assert torch.allclose(maps["region"].sum(-1), torch.ones(()), atol=1e-5)


@pytest.mark.parametrize("graph", ["crg", "distance", "attention", "recurrent"])
def test_adjacency_row_stochastic(graph):
    cfg = cfg_of(graph=graph)
    model = build_model(cfg, seed=1)
    _, maps = model.represent(make_obs(cfg, 2, 2), return_maps=True)
    a = maps["adjacency"]
    assert (a >= 0).all()
    assert torch.allclose(a.sum(-1), torch.ones(()), atol=1e-5)
    if graph == "crg":
        assert torch.equal(a, model.extractor.graph.learned_adjacency())


@pytest.mark.parametrize("kw", [{}, dict(graph="distance"), dict(graph="attention"), dict(graph="recurrent"),
                                dict(variant="baseline"), dict(region=False)])
def test_absent_rows_contribute_nothing(kw):
    cfg = cfg_of(**kw)
    model = build_model(cfg, seed=0)
    obs = make_obs(cfg, 2, 2)
    rep = model.represent(obs)
    absent = ~obs.present[..., None]
    noisy = obs._replace(
        nodes=obs.nodes + 5 * torch.randn_like(obs.nodes) * absent,
        appearance=obs.appearance + 5 * torch.randn_like(obs.appearance) * absent,
    )
    assert torch.allclose(model.represent(noisy), rep, atol=1e-5)


@pytest.mark.parametrize("kw", [{}, dict(graph="recurrent"), dict(graph="distance"), dict(temporal=False)])
def test_padding_frames_change_nothing(kw):
    cfg = cfg_of(**kw)
    model = build_model(cfg, seed=0)
    obs = make_obs(cfg, 2, 1, pad=2)
    rep = model.represent(obs)
    pad = ~obs.valid
    noisy = obs._replace(
        features=obs.features + torch.randn_like(obs.features) * pad[..., None, None, None],
        nodes=obs.nodes + torch.rand_like(obs.nodes) * pad[..., None, None],
        appearance=obs.appearance + torch.randn_like(obs.appearance) * pad[..., None, None],
        present=obs.present | pad[..., None],
    )
    assert torch.allclose(model.represent(noisy), rep, atol=1e-5)


@pytest.mark.parametrize("kw", SWITCHES[:1] + [dict(graph=g) for g in ("distance", "attention", "recurrent")]
                         + [dict(temporal=False), dict(spatial=False), dict(region=False), dict(crg=False),
                            dict(variant="baseline"), dict(variant="detection"), dict(gcn_order=2),
                            dict(action_feedback=True), dict(target_token=False)])
def test_gradients_reach_every_parameter(kw):
    cfg = cfg_of(**kw)
    model = build_model(cfg, seed=0)
    obs = make_obs(cfg, 3, 2)
    rep = model.represent(obs)
    prev = torch.tensor([[6, 0], [1, 2], [3, 4]])
    logits, value, _ = model.policy(rep, prev, obs.target)
    loss = logits.square().mean() + value.square().mean() + model.action_head(rep, obs.target).square().mean()
    loss = loss + model.goal_logit(rep, obs.target).square().mean()
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, dead
    if cfg.variant == "crg-tsr" and cfg.graph in ("crg", "recurrent") and cfg.crg:
        assert model.extractor.graph.E1.grad.abs().sum() > 0


def test_disabled_modules_have_no_parameters():
    names = {n for n, _ in build_model(cfg_of(), 0).named_parameters()}
    assert any(n.startswith("extractor.graph.E1") for n in names)
    for switch, prefixes in [
        ("temporal", ("extractor.temporal",)),
        ("spatial", ("extractor.spatial", "extractor.node_pos")),
        ("region", ("extractor.region", "extractor.input_proj")),
        ("crg", ("extractor.graph.E",)),
    ]:
        off = {n for n, _ in build_model(cfg_of(**{switch: False}), 0).named_parameters()}
        assert not [n for n in off if n.startswith(prefixes)], switch
        assert [n for n in names if n.startswith(prefixes)], switch
    dist = {n for n, _ in build_model(cfg_of(graph="distance"), 0).named_parameters()}
    assert not [n for n in dist if n.startswith("extractor.graph.") and not n.startswith("extractor.graph.W")]
    base = {n for n, _ in build_model(cfg_of(variant="baseline"), 0).named_parameters()}
    assert {n.split(".")[1] for n in base if n.startswith("extractor.")} == {"fc"}


def test_seeded_construction_is_deterministic():
    cfg = cfg_of(graph="recurrent")
    a, b, c = build_model(cfg, 3), build_model(cfg, 3), build_model(cfg, 4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("kw", [{}, dict(graph="recurrent"), dict(graph="attention"), dict(variant="baseline")])
def test_batched_windows_equal_single_windows(kw):
    cfg = cfg_of(seq_len=3, **kw)
    model = build_model(cfg, seed=0)
    t = 4
    obs = make_obs(cfg, 2, t, pad=1)
    rep = model.represent(obs)
    for step in range(t):
        window = Observations(*(x[:, step : step + cfg.seq_len] for x in obs[:5]), obs.target)
        assert torch.allclose(model.represent(window)[:, 0], rep[:, step], atol=1e-5)


def test_policy_sequence_equals_stepping():
    cfg = cfg_of()
    model = build_model(cfg, seed=0)
    b, t = 3, 5
    rep = torch.randn(b, t, model.rep_dim)
    prev = torch.randint(0, NUM_ACTIONS + 1, (b, t))
    target = torch.randint(0, 22, (b,))
    state0 = (torch.randn(cfg.lstm_layers, b, cfg.hidden), torch.randn(cfg.lstm_layers, b, cfg.hidden))
    logits, value, (h, c) = model.policy(rep, prev, target, state0)
    state = state0
    for step in range(t):
        lg, v, state = model.policy(rep[:, step : step + 1], prev[:, step : step + 1], target, state)
        assert torch.allclose(lg[:, 0], logits[:, step], atol=1e-5)
        assert torch.allclose(v[:, 0], value[:, step], atol=1e-5)
    assert torch.allclose(state[0], h, atol=1e-5) and torch.allclose(state[1], c, atol=1e-5)
    zero = model.initial_state(b)
    assert torch.allclose(model.policy(rep, prev, target, None)[0], model.policy(rep, prev, target, zero)[0])


def test_lstm_sequence_gradients_equal_stepping():
    """The sequence path's written-out BPTT (:class:`_Recurrence`) against autograd through the
    stepped cells, for the inputs, every weight and the initial state; and gradcheck in fp64."""
    torch.manual_seed(0)
    lstm = StackedLSTM(7, 6, 2)
    x = torch.randn(3, 5, 7, requires_grad=True)
    state = tuple(torch.randn(2, 3, 6, requires_grad=True) for _ in range(2))

    def loss_of(out, h, c):
        return out.square().sum() + h.sum() + c.square().sum()

    out, (h, c) = lstm(x, state)
    seq = torch.autograd.grad(loss_of(out, h, c), [x, *state, *lstm.parameters()])
    outs, s = [], state
    for k in range(x.shape[1]):
        o, s = lstm(x[:, k : k + 1], s)
        outs.append(o)
    step = torch.autograd.grad(loss_of(torch.cat(outs, 1), *s), [x, *state, *lstm.parameters()])
    for a, b in zip(seq, step):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
    args = [torch.randn(2, 4, 12, dtype=torch.float64, requires_grad=True),
            torch.randn(12, 3, dtype=torch.float64, requires_grad=True),
            torch.randn(2, 3, dtype=torch.float64, requires_grad=True),
            torch.randn(2, 3, dtype=torch.float64, requires_grad=True)]
    assert torch.autograd.gradcheck(_Recurrence.apply, args)
    keep = torch.tensor([[1.0, 0.0, 1.0, 1.0], [1.0, 1.0, 1.0, 0.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(_Recurrence.apply, [*args, keep])
    assert lstm(x[:, :0], state)[0].shape == (3, 0, 6)  # an empty sequence keeps the state

    # resets: the state zeroed before the marked steps == stepping with the state zeroed there
    reset = torch.zeros(3, 5, dtype=torch.bool)
    reset[0, 2] = reset[1, 0] = reset[2, 1] = reset[2, 4] = True
    out, (h, c) = lstm(x, state, reset)
    seq = torch.autograd.grad(loss_of(out, h, c), [x, *state, *lstm.parameters()])
    outs, s = [], state
    for k in range(x.shape[1]):
        keep_k = (~reset[:, k]).float()[None, :, None]
        o, s = lstm(x[:, k : k + 1], (s[0] * keep_k, s[1] * keep_k))
        outs.append(o)
    step = torch.autograd.grad(loss_of(torch.cat(outs, 1), *s), [x, *state, *lstm.parameters()])
    for a, b in zip(seq, step):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
    assert (seq[1][:, 1] == 0).all() and (seq[2][:, 1] == 0).all()  # row 1 reset at once: its state unused

    # grad_in_place (an A3C worker's LSTM): the same gradients, added into existing buffers
    inplace = copy.deepcopy(lstm)
    inplace.grad_in_place = True
    for a, b in zip(lstm.parameters(), inplace.parameters()):
        a.grad = torch.randn_like(a)  # something to accumulate onto
        b.grad = a.grad.clone()
    buffers = [p.grad for p in inplace.parameters()]
    for net in (lstm, inplace):
        out, (h, c) = net(x, state, reset)
        nodes, todo = set(), [out.grad_fn]
        while todo:  # the autograd graph's node types
            node = todo.pop()
            nodes.add(type(node).__name__)
            todo += [n for n, _ in node.next_functions if n is not None]
        assert ("_SequenceProjectionBackward" in nodes) == net.grad_in_place
        loss_of(out, h, c).backward()
    for a, b, buf in zip(lstm.parameters(), inplace.parameters(), buffers):
        assert b.grad is buf and torch.allclose(a.grad, b.grad, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_full_model_overfits_tiny_batch(precision):
    """On each numeric path (forced: ``auto`` would pick one by the CPU)."""
    torch.manual_seed(0)
    cfg = cfg_of(precision=precision)
    model = build_model(cfg, seed=0)
    obs = make_obs(cfg, 16, 1, seed=5)
    labels = torch.randint(0, NUM_ACTIONS, (16, 1))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(150):
        logits = model.action_head(model.represent(obs), obs.target)
        loss = torch.nn.functional.cross_entropy(logits.flatten(0, 1), labels.flatten())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if (logits.argmax(-1) == labels).all():
            break
    assert (model.action_head(model.represent(obs), obs.target).argmax(-1) == labels).all()


@pytest.mark.parametrize("precision, tolerance", [("fp32", 1e-5), ("bf16", 2e-2)])
@pytest.mark.parametrize("kw", [{}, dict(graph="attention", region_causal=True, seq_len=6)],
                         ids=["default", "attention-graph,causal,L=6"])
def test_fast_paths_equal_the_reference(kw, precision, tolerance):
    """The layers' fast kernels (SDPA, block-diagonal heads, folded single-query projections,
    the SDGCN's bf16 cast) against the plain fp32 reference, F and all gradients: to float
    rounding in fp32, with bf16 matmuls within ``tolerance`` (F: of its largest value; the
    gradients: relative error of the whole gradient vector, ``tolerance`` x 5)."""
    from toolkit.models.layers import numeric_path, reference_numerics

    cfg = cfg_of(precision=precision, **kw)
    model = build_model(cfg, seed=0)
    obs = make_obs(cfg, 3, 2, pad=1)

    def run():
        model.zero_grad(set_to_none=True)
        rep = model.represent(obs)
        (rep.square().sum() + model.action_head(rep, obs.target).sum()).backward()
        return rep.detach(), torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])

    fast, fast_grad = run()
    with reference_numerics():
        assert numeric_path(obs.features) == "reference"
        ref, ref_grad = run()
    assert numeric_path(obs.features) == "fp32"
    assert torch.allclose(model.represent(obs, return_maps=True)[0], ref, atol=1e-6)  # maps: the reference
    assert (fast - ref).abs().max() <= tolerance * ref.abs().max()
    assert fast_grad.shape == ref_grad.shape
    assert (fast_grad - ref_grad).norm() <= 5 * tolerance * ref_grad.norm()


def test_bf16_close_to_fp32():
    cfg = cfg_of()
    fp32 = build_model(cfg, seed=0)
    bf16 = build_model(dataclasses.replace(cfg, precision="bf16"), seed=0)
    obs = make_obs(cfg, 2, 2)
    a, b = fp32.represent(obs), bf16.represent(obs)
    assert b.dtype == torch.float32
    assert (a - b).abs().max() < 0.1 * a.abs().max()


def test_config_roundtrip_and_validation():
    cfg = cfg_of(graph="attention", seq_len=6)
    d = cfg.to_dict()
    assert ModelConfig.from_dict(d) == cfg and isinstance(ModelConfig.from_dict(d).feature_hw, tuple)
    for bad in (dict(graph="nope"), dict(seq_len=0), dict(seq_len=10**8), dict(layers=10**20), dict(d_model=30, heads=4),
                dict(crg=False, graph="distance"), dict(precision="fp8"), dict(distance_sigma=float("nan"))):
        with pytest.raises(CrgnavError):
            cfg_of(**bad).validate()
    with pytest.raises(CrgnavError, match="unknown model kind 'x'"):
        build_model(cfg_of(variant="x"))  # the kind is checked against the registry
    with pytest.raises(CrgnavError):
        ModelConfig.from_dict({**d, "bogus": 1})

    class FakeDataset:
        feature_shape = (512, 7, 7)
        appearance_dim = 64

    got = ModelConfig.for_dataset(FakeDataset(), seq_len=2)
    assert got.feature_hw == (7, 7) and got.appearance_dim == 64 and got.seq_len == 2
    model = build_model(cfg_of(), 0)
    with pytest.raises(CrgnavError):
        model.represent(make_obs(cfg_of(feature_hw=(3, 3)), 1, 1))


MAPS_VARIANTS = [{}, dict(crg=False), dict(temporal=False), dict(spatial=False), dict(region=False),
                 *(dict(graph=g) for g in ("distance", "attention", "recurrent"))]


@pytest.mark.parametrize("kw", MAPS_VARIANTS, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()) or "default")
def test_represent_with_maps_equals_represent(kw):
    """The figures' path (``return_maps=True``, attention weights kept) computes the same F."""
    cfg = cfg_of(**kw)
    model = build_model(cfg, seed=0).eval()
    obs = make_obs(cfg, 2, 3, pad=1)
    with torch.no_grad():
        plain = model.represent(obs)
        with_maps, maps = model.represent(obs, return_maps=True)
    assert torch.allclose(plain, with_maps, atol=1e-5, rtol=1e-5), (plain - with_maps).abs().max()
    assert maps or not (cfg.temporal or cfg.spatial or cfg.region)
