"""CRG-TSR: the category relation graph and the temporal, spatial and region attention
modules, the paper's model (Sections 3.2-3.5) and its ablations (``ModelConfig``'s ``crg``,
``temporal``, ``spatial``, ``region`` and ``graph`` switches).

Shapes: B batch, T output steps, L = ``config.seq_len``, T' = T + L - 1 input frames,
N = 22 categories, d = ``config.d_model``, HW image tokens.

Where the paper is silent or the brief deviates (all documented in ``ModelConfig``):
- Graph convolution: the paper's Z = ReLU(A X W) (``gcn_order=1``, no bias, so an all-absent
  frame gives Z = 0); the authors' diffusion GCN [X, AX, A^2 X] W with ``gcn_order=2``.
- temporal=False passes the graph sequence straight to the spatial module (keys/values are
  the raw Z_{t-L+1..t}); with spatial=False too, only the current Z_t is used.
- crg=False: identity adjacency, no mixing between category nodes anywhere.
- ``target_token``: F also carries the target node's graph token (not in the paper).
- Frames with ``valid=False`` are masked out of X and out of every attention over time; the
  current frame is always attended to.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from toolkit.models.config import NODE_WIDTH, ModelConfig
from toolkit.models.extractor import N, check_observations, node_features, target_rows, windows
from toolkit.models.inputs import Observations
from toolkit.models.layers import SDGCN, MultiHeadAttention, sine_position_2d


# ---------------------------------------------------------------------- graphs
class GraphBuilder(nn.Module):
    """Adjacency (Table 6 variants) and the graph convolution Z = ReLU(A X W).

    ``forward`` returns Z windows (B, T, L, N, d), the adjacency for each window frame
    (None = identity, (N, N) global, or (B, T, L, N, N)), and the current frame's adjacency.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.kind = cfg.graph if cfg.crg else "identity"
        c = cfg.dict_dim
        if self.kind in ("crg", "recurrent"):
            self.E1 = nn.Parameter(torch.randn(N, c) / c**0.5)
            self.E2 = nn.Parameter(torch.randn(N, c) / c**0.5)
        if self.kind == "attention":
            self.wq = nn.Linear(cfg.node_dim, cfg.d_model)
            self.wk = nn.Linear(cfg.node_dim, cfg.d_model)
        if self.kind == "recurrent":
            self.gru_in = nn.Linear(cfg.node_dim, 2 * c)
            self.gru = nn.GRUCell(2 * c, 2 * c)
        self.W = nn.Linear(cfg.node_dim, (1 if cfg.gcn_order == 1 else 3) * cfg.d_model, bias=False)

    def learned_adjacency(self) -> Tensor:
        """A = row-softmax(ReLU(E1 E2^T)), (N, N)."""
        return F.relu(self.E1 @ self.E2.T).softmax(-1)

    def _per_frame(self, x: Tensor, present: Tensor) -> Tensor:  # -> (B, T', N, N)
        eye = torch.eye(N, dtype=torch.bool, device=x.device)
        pair = (present[..., :, None] & present[..., None, :]) | eye  # self-loops keep rows defined
        if self.kind == "distance":
            box = x[..., :4]
            p = torch.stack([(box[..., 0] + box[..., 2]) / 2, (box[..., 1] + box[..., 3]) / 2, x[..., 6]], -1)
            d2 = (p[..., :, None, :] - p[..., None, :, :]).square().sum(-1)  # (B, T', N, N)
            k = torch.exp(-d2 / (2 * self.cfg.distance_sigma**2)) * pair
            return k / k.sum(-1, keepdim=True)
        # attention
        scores = self.wq(x) @ self.wk(x).transpose(-1, -2) / self.cfg.d_model**0.5
        return scores.masked_fill(~pair, float("-inf")).softmax(-1)

    def _recurrent(self, xw: Tensor, valid: Tensor) -> Tensor:  # xw (B,T,L,N,2c), valid (B,T,L)
        b, t, length, _, c2 = xw.shape
        h = torch.cat([self.E1, self.E2], -1).expand(b * t, N, c2).reshape(-1, c2)
        adjs = []
        for k in range(length):  # L (<= a few) GRU updates per window; frames batched
            new = self.gru(xw[:, :, k].reshape(-1, c2), h)
            keep = valid[:, :, k].reshape(b * t, 1, 1).expand(b * t, N, 1).reshape(-1, 1)
            h = torch.where(keep, new, h)
            e1, e2 = h.view(b * t, N, c2).split(c2 // 2, -1)
            adjs.append(F.relu(e1 @ e2.transpose(-1, -2)).softmax(-1))  # (B*T, N, N)
        return torch.stack(adjs, 1).view(b, t, length, N, N)

    def forward(self, x: Tensor, obs: Observations) -> tuple[Tensor, Tensor | None, Tensor | None]:
        length, d = self.cfg.seq_len, self.cfg.d_model
        mask = obs.present & obs.valid[..., None]
        if self.kind == "identity":
            adj = None
        elif self.kind == "crg":
            adj = self.learned_adjacency()  # (N, N)
        elif self.kind == "recurrent":
            adj = self._recurrent(windows(self.gru_in(x), length), windows(obs.valid, length))
        else:
            adj = self._per_frame(x, mask)  # (B, T', N, N), per frame

        def mix(a: Tensor | None, y: Tensor) -> Tensor:
            return y if a is None else a @ y

        xw = self.W(x)  # (B, T', N, d or 3d), X W computed once per frame
        if self.kind == "recurrent":
            xw = windows(xw, length)  # adjacency differs per window: mix per window frame
        parts = xw.split(d, -1)
        if self.cfg.gcn_order == 1:
            z = F.relu(mix(adj, parts[0]))
        else:
            z = F.relu(parts[0] + mix(adj, parts[1]) + mix(adj, mix(adj, parts[2])))
        if self.kind != "recurrent":
            z = windows(z, length)  # (B, T, L, N, d)
            if adj is not None and adj.dim() == 4:
                adj = windows(adj, length)  # (B, T, L, N, N)
        adj_cur = adj[:, :, -1] if adj is not None and adj.dim() == 5 else adj
        return z, adj, adj_cur


# ---------------------------------------------------------------------- TSR modules
class _AttentionThenGCN(nn.Module):
    """The parts of a TSR layer: attention and SDGCN, each followed by a residual LayerNorm."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(cfg.d_model, cfg.heads)
        self.gcn = SDGCN(cfg.d_model)
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.norm2 = nn.LayerNorm(cfg.d_model)


class TemporalLayer(_AttentionThenGCN):
    """Per-node self-attention over the L frames, then SDGCN over nodes in each frame."""

    def forward(self, h: Tensor, key_mask: Tensor, adj: Tensor | None, need: bool) -> tuple[Tensor, Tensor | None]:
        b, t, length, n, d = h.shape  # h (B, T, L, N, d)
        seq = h.permute(0, 1, 3, 2, 4).reshape(b * t * n, length, d)  # (B*T*N, L, d)
        mask = key_mask[:, :, None, :].expand(b, t, n, length).reshape(b * t * n, length)
        a, w = self.attn(seq, seq, mask, need)
        seq = self.norm1(seq + a)
        # back to frame-major as a contiguous copy: the SDGCN, residual and norm over a strided
        # view each cost more than the one copy
        h = seq.view(b, t, n, length, d).transpose(2, 3).contiguous()  # (B, T, L, N, d)
        h = self.norm2(h + self.gcn(h, adj))
        return h, w


class SpatialLayer(_AttentionThenGCN):
    """Current graph (+ node position) queries each node's sequence, then SDGCN over nodes."""

    def forward(self, q: Tensor, memory: Tensor, key_mask: Tensor, adj: Tensor | None, need: bool):
        b, t, n, d = q.shape  # q (B, T, N, d); memory (B*T*N, L, d); key_mask (B*T*N, L)
        a, w = self.attn.single_query(q.reshape(b * t * n, d), memory, key_mask, need)
        q = self.norm1(q + a.view(b, t, n, d))
        q = self.norm2(q + self.gcn(q, adj))
        return q, w


class RegionLayer(nn.Module):
    """Decoder block: (masked) self-attention over image tokens, cross-attention to the graph
    tokens, feed-forward; post-norm residuals."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.causal = cfg.region_causal
        self.self_attn = MultiHeadAttention(cfg.d_model, cfg.heads)
        self.cross_attn = MultiHeadAttention(cfg.d_model, cfg.heads)
        self.ffn = nn.Sequential(nn.Linear(cfg.d_model, cfg.ffn_dim), nn.ReLU(), nn.Linear(cfg.ffn_dim, cfg.d_model))
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.norm3 = nn.LayerNorm(cfg.d_model)

    def forward(self, x: Tensor, graph: Tensor, need: bool):  # x (M, HW, d), graph (M, N, d)
        a, ws = self.self_attn(x, x, None, need, causal=self.causal)
        x = self.norm1(x + a)
        a, wc = self.cross_attn(x, graph, None, need)
        x = self.norm2(x + a)
        x = self.norm3(x + self.ffn(x))
        return x, ws, wc


# ---------------------------------------------------------------------- the extractor
class CRGTSR(nn.Module):
    """Category relation graph + temporal, spatial and region attention -> F (B, T, rep_dim)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.graph = GraphBuilder(cfg)
        if cfg.temporal:
            self.temporal_pos = nn.Parameter(torch.randn(cfg.seq_len, d) * 0.02)
            self.temporal = nn.ModuleList(TemporalLayer(cfg) for _ in range(cfg.layers))
        if cfg.spatial:
            self.node_pos = nn.Parameter(torch.randn(N, d) * 0.02)
            self.spatial = nn.ModuleList(SpatialLayer(cfg) for _ in range(cfg.layers))
        # [ReLU(A F_a), F_r (7 detection values + indicator), H^S] -> graph tokens
        self.token_mlp = nn.Sequential(nn.Linear(cfg.appearance_dim + NODE_WIDTH + d, d), nn.ReLU(), nn.Linear(d, d))
        if cfg.region:
            self.input_proj = nn.Linear(cfg.feature_channels, d)  # the 1x1 conv
            self.register_buffer("image_pos", sine_position_2d(*cfg.feature_hw, d), persistent=False)
            self.region = nn.ModuleList(RegionLayer(cfg) for _ in range(cfg.layers))
            self.rep_dim = cfg.num_tokens * d
        else:
            self.rep_dim = N * d + cfg.feature_channels
        if cfg.target_token:
            self.rep_dim += d

    def forward(self, obs: Observations, return_maps: bool = False) -> tuple[Tensor, dict[str, Tensor]]:
        cfg, length, d = self.cfg, self.cfg.seq_len, self.cfg.d_model
        t = check_observations(obs, cfg)
        b = obs.valid.shape[0]
        maps: dict[str, Tensor] = {}
        x = node_features(obs)  # (B, T', N, Cn)
        x_cur = x[:, length - 1 :]  # (B, T, N, Cn)
        z, adj, adj_cur = self.graph(x, obs)  # z (B, T, L, N, d)
        if return_maps:
            maps["adjacency"] = torch.eye(N, device=x.device) if adj_cur is None else adj_cur
        key_mask = windows(obs.valid, length).clone()  # (B, T, L)
        key_mask[..., -1] = True  # the current frame always takes part

        # temporal attention: per node over the window, then SDGCN per frame
        h = z
        if cfg.temporal:
            h = h + self.temporal_pos[:, None, :].to(h.dtype)
            for layer in self.temporal:
                h, w = layer(h, key_mask, adj, return_maps)
            if return_maps:
                maps["temporal"] = w.view(b, t, N, cfg.heads, length, length)

        # spatial attention: query = current graph + node position, keys/values = node sequences
        if cfg.spatial:
            memory = h.permute(0, 1, 3, 2, 4).reshape(b * t * N, length, d)
            mem_mask = key_mask[:, :, None, :].expand(b, t, N, length).reshape(b * t * N, length)
            hs = z[:, :, -1] + self.node_pos.to(z.dtype)
            for layer in self.spatial:
                hs, w = layer(hs, memory, mem_mask, adj_cur, return_maps)
            if return_maps:
                maps["spatial"] = w.view(b, t, N, cfg.heads, length)
        else:
            hs = h[:, :, -1]  # (B, T, N, d)

        # [ReLU(A F_a), F_r, H^S] -> graph tokens
        fa = x_cur[..., NODE_WIDTH:]
        fa = fa if adj_cur is None else adj_cur @ fa
        tokens = self.token_mlp(torch.cat([F.relu(fa), x_cur[..., :NODE_WIDTH], hs], -1))  # (B, T, N, d)

        # the target node's own token, a direct path from its detection to F (target_token)
        extra = [target_rows(tokens, obs.target)] if cfg.target_token else []
        feats = obs.features[:, length - 1 :]  # (B, T, C, h, w), the current frames
        if not cfg.region:
            pooled = feats.mean((-1, -2))  # (B, T, C)
            return torch.cat([tokens.flatten(2), pooled, *extra], -1), maps

        # region attention: image tokens query the graph tokens
        img = self.input_proj(feats.flatten(3).transpose(-1, -2).reshape(b * t, cfg.num_tokens, -1))
        img = img + self.image_pos  # (B*T, HW, d)
        graph_tokens = tokens.reshape(b * t, N, d)
        for layer in self.region:
            img, ws, wc = layer(img, graph_tokens, return_maps)
        if return_maps:
            maps["region_self"] = ws.view(b, t, cfg.heads, cfg.num_tokens, cfg.num_tokens)
            maps["region"] = wc.view(b, t, cfg.heads, cfg.num_tokens, N)
        return torch.cat([img.reshape(b, t, cfg.num_tokens * d), *extra], -1), maps
