"""Global geometric graph on the coarse clusters (spec §2.5, §2.6).

One shared module runs on every cluster graph (each side of each sample independently): an
EdgeConv stack on the kNN graph of the cluster centres, then one multi-head attention layer with
an additive angular positional term, then a LayerNorm residual.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .config import DGCGNNConfig
from .edgeconv import EdgeConv
from .graph import NeighbourGraph, square_distance
from .segments import Segments


class SinusoidalEmbedding(nn.Module):
    """Parameter-free sin/cos embedding, interleaved: PE_2u = sin(a·ω_u), PE_2u+1 = cos(a·ω_u)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        exponent = torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim)
        self.register_buffer("div_term", torch.exp(exponent))

    def forward(self, values: Tensor) -> Tensor:
        omega = values[..., None].float() * self.div_term
        return torch.stack([torch.sin(omega), torch.cos(omega)], dim=-1).flatten(-2)


def centre_knn(centres: Tensor, k: int, clamp: float) -> Tensor:
    """(S, K, 2) -> (S, K, k) neighbours among the cluster centres, self (topk column 0) dropped."""
    with torch.no_grad(), torch.autocast(centres.device.type, enabled=False):
        dist = square_distance(centres, centres, clamp)
        return dist.topk(k + 1, dim=-1, largest=False, sorted=True).indices[..., 1:]


class CoarseGraph(nn.Module):
    """EdgeConv + angular-aware multi-head self-attention over the K cluster nodes of a set."""

    def __init__(self, cfg: DGCGNNConfig) -> None:
        super().__init__()
        dim = cfg.feature_dim
        self.cfg = cfg
        self.edge = EdgeConv(dim, cfg.instance_norm_eps, cfg.leaky_slope)
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        if cfg.use_angular:
            self.angle_embedding = SinusoidalEmbedding(cfg.pe_dim)
            self.angle_proj = nn.Linear(cfg.pe_dim, dim)
            self.p = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def angular_term(self, centres: Tensor, knn: Tensor) -> Tensor:
        """A_ij = mean over z ∈ N(i) of Linear(PE(0.5·atan2(r·a, |r||a|))), r = c_z − c_i,
        a = c_j − c_i, for every ordered node pair (i, j): (S, K, K, dim)."""
        with torch.autocast(centres.device.type, enabled=False):
            rel = centres[:, None, :, :] - centres[:, :, None, :]  # (S, i, j, 2) = c_j − c_i
            ref = torch.gather(rel, 2, knn[..., None].expand(-1, -1, -1, rel.shape[-1]))
            dot = torch.einsum("sizc,sijc->sijz", ref, rel)
            norms = rel.norm(dim=-1)[..., None] * ref.norm(dim=-1)[:, :, None, :]
            angle = torch.atan2(dot, norms) * self.cfg.angular_factor
        return self.angle_proj(self.angle_embedding(angle)).float().mean(dim=3)

    def forward(self, feats: Tensor, centres: Tensor) -> tuple[Tensor, Tensor]:
        """feats (S, K, C), centres (S, K, 2) -> global features (S, K, C) and the centre kNN."""
        sets, nodes, dim = feats.shape
        cfg = self.cfg
        knn = centre_knn(centres, min(cfg.coarse_k, nodes - 1), cfg.knn_clamp)
        segs = Segments([nodes] * sets, feats.device)
        graph = NeighbourGraph(
            knn.reshape(sets * nodes, -1),
            torch.full((sets * nodes,), knn.shape[-1], device=feats.device),
            segs,
        )
        g = self.edge(feats.reshape(sets * nodes, dim), graph).view(sets, nodes, dim)
        heads = cfg.num_heads
        split = (sets, nodes, heads, dim // heads)
        q = self.q(g).view(split)
        k = self.k(g).view(split)
        v = self.v(g).view(split)
        scores = torch.einsum("sihc,sjhc->shij", q, k).float()
        if cfg.use_angular:
            p = self.p(self.angular_term(centres, knn)).view(sets, nodes, nodes, heads, -1)
            scores = scores + torch.einsum("sihc,sijhc->shij", q, p).float()
        attn = torch.softmax(scores / math.sqrt(dim // heads), dim=-1)
        o = torch.einsum("shij,sjhc->sihc", attn, v.float()).reshape(sets, nodes, dim)
        return self.norm(g + self.out(o).float()), knn
