"""Message-passing layers of the local stage (spec §2.5, §2.8, §2.9).

* :class:`EdgeConv` — the "self" layer, also the trunk of the coarse GCN.
* :class:`LoFTRLayer` — the "cross" layer and the hierarchical cluster attention, with LoFTR's
  linear attention restricted to groups of rows (one group per sample or per cluster).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .graph import NeighbourGraph
from .segments import CHUNK, Chunks, instance_norm


def _gather_max(x: Tensor, graph: NeighbourGraph) -> Tensor:
    """max over neighbours of x[nbr], (P, C), one k-slot at a time (no (P, k, C) tensor)."""
    slots = graph.nbr_slots
    out = x.index_select(0, slots[0])
    if torch.is_grad_enabled():
        for slot in slots[1:]:
            out = torch.maximum(out, x.index_select(0, slot))
        return out
    buf = torch.empty_like(out)
    for slot in slots[1:]:
        torch.maximum(out, torch.index_select(x, 0, slot, out=buf), out=out)
    return out


def edge_block(
    x: Tensor, weight: Tensor, graph: NeighbourGraph, eps: float, slope: float
) -> Tensor:
    """max_j LReLU(IN2d(W [x_i ‖ x_j − x_i])) over the kNN grid, exactly, in O(P·C) memory.

    W [x_i ‖ x_j − x_i] = (W_a − W_b) x_i + W_b x_j = h_i + g_j, so the linear layer runs once per
    point. The InstanceNorm2d statistics over all (i, j) edges follow from per-point sums, and
    since LReLU∘IN is increasing, the max over j commutes inward: max_j g_j is all that is needed.
    """
    c_in = x.shape[1]
    c_out = weight.shape[0]
    with torch.autocast(x.device.type, enabled=False):
        split = torch.cat([weight[:, :c_in] - weight[:, c_in:], weight[:, c_in:]])
    # Two products, not one of the stacked weight: the neighbour gathers need contiguous rows.
    h = F.linear(x, split[:c_out]).float()
    g = F.linear(x, split[c_out:]).float()
    segs = graph.segs
    edges = graph.edges.clamp(min=1)[:, None]
    mean_h = segs.mean(h)
    mean_g = segs.weighted_sum(g, graph.in_degree) / edges  # each g_j counts once per edge
    h_c = segs.affine(h, mean_h)
    g_c = segs.affine(g, mean_g)
    nbr_sum = F.embedding_bag(graph.nbr, g_c, mode="sum", per_sample_weights=graph.weight)
    # Edge-grid variance: (1/E) Σ_i Σ_j (h_c,i + g_c,j)² = mean_i h_c,i·(h_c,i + 2/k Σ_j g_c,j)
    # + (1/E) Σ_j deg_j g_c,j², with E = n·k edges per set.
    h_term = torch.addcmul(h_c, nbr_sum, 2.0 / graph.k.to(h.dtype)[:, None])
    var = segs.mean(h_c * h_term) + segs.weighted_sum(g_c.square(), graph.in_degree) / edges
    scale = torch.rsqrt(var.clamp(min=0) + eps)
    # _gather_max returns a fresh tensor, so adding h in place is safe under autograd too.
    y = segs.affine(_gather_max(g, graph).add_(h), mean_h + mean_g, scale)
    return F.leaky_relu_(y, slope)


class EdgeConv(nn.Module):
    """DGCNN/Predator EdgeConv stack: C→C, 2C→2C on the same graph, then [x0‖x1‖x2] 4C→C.

    Bias-free 1x1 convolutions, InstanceNorm over the point×neighbour grid, LeakyReLU(0.2). The
    output replaces the input (no residual).
    """

    def __init__(self, dim: int, eps: float, slope: float) -> None:
        super().__init__()
        self.conv1 = nn.Linear(2 * dim, dim, bias=False)
        self.conv2 = nn.Linear(2 * dim, 2 * dim, bias=False)
        self.conv3 = nn.Linear(4 * dim, dim, bias=False)
        self.eps = eps
        self.slope = slope

    def forward(self, x: Tensor, graph: NeighbourGraph) -> Tensor:
        x1 = edge_block(x, self.conv1.weight, graph, self.eps, self.slope)
        x2 = edge_block(x1, self.conv2.weight, graph, self.eps, self.slope)
        # W3 [x ‖ x1 ‖ x2] as three accumulated products: no (P, 4C) concatenation.
        w0, w1, w2 = self.conv3.weight.split([x.shape[1], x1.shape[1], x2.shape[1]], dim=1)
        x3 = torch.addmm(torch.addmm(F.linear(x, w0), x1, w1.t()), x2, w2.t())
        return F.leaky_relu_(instance_norm(x3, graph.segs, self.eps), self.slope)


def linear_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    eps: float,
    q_groups: Tensor | None = None,
    kv_groups: Tensor | None = None,
    num_groups: int = 1,
) -> Tensor:
    """LoFTR linear attention, φ = elu + 1, where a query only attends to keys of its own group.

    q (Pq, H, d), k (Pk, H, d), v (Pk, H, e) -> (Pq, H, e). Per group it needs only the sums
    Σ φ(k) vᵀ and Σ φ(k), computed chunk-wise over rows sorted by group.
    """
    q = F.elu(q) + 1
    k = F.elu(k) + 1
    if num_groups == 1:
        kv = torch.einsum("shd,she->hde", k, v)
        num = torch.einsum("lhd,hde->lhe", q, kv)
        den = torch.einsum("lhd,hd->lh", q, k.sum(0))
        return num.float() / (den.float()[..., None] + eps)
    assert q_groups is not None and kv_groups is not None
    kv_chunks = Chunks(kv_groups, num_groups, CHUNK)
    kv_part = torch.einsum("clhd,clhe->chde", kv_chunks.gather(k), kv_chunks.gather(v)).float()
    kv = kv_part.new_zeros(num_groups, *kv_part.shape[1:]).index_add_(0, kv_chunks.group, kv_part)
    k_sum = k.new_zeros(num_groups, *k.shape[1:]).index_add_(0, kv_groups, k)
    q_chunks = kv_chunks if q_groups is kv_groups else Chunks(q_groups, num_groups, CHUNK)
    num_part = torch.einsum("clhd,chde->clhe", q_chunks.gather(q), kv[q_chunks.group])
    num = num_part[q_chunks.row_chunk, q_chunks.row_slot].float()
    den = (q.float() * k_sum.float()[q_groups]).sum(-1)
    return num / (den[..., None] + eps)


class LoFTRLayer(nn.Module):
    """LoFTR encoder layer: x + LN2(MLP([x ‖ LN1(merge(LinAtt(q(x), k(s), v(s))))])), no bias."""

    def __init__(self, dim: int, heads: int, eps: float) -> None:
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, 2 * dim, bias=False), nn.ReLU(), nn.Linear(2 * dim, dim, bias=False)
        )
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.eps = eps

    def forward(
        self,
        x: Tensor,
        source: Tensor,
        x_groups: Tensor | None = None,
        source_groups: Tensor | None = None,
        num_groups: int = 1,
    ) -> Tensor:
        """x (P, C) attends to the rows of ``source`` in its own group (all rows if one group)."""
        rows, dim = x.shape
        heads = (self.heads, dim // self.heads)
        # Projections of the same input share one matmul (stacked weights): same FLOPs, fewer
        # and wider products.
        if source is x:
            weight = torch.cat([self.q_proj.weight, self.k_proj.weight, self.v_proj.weight])
            q, k, v = F.linear(x, weight).split(dim, dim=1)
        else:
            q = self.q_proj(x)
            weight = torch.cat([self.k_proj.weight, self.v_proj.weight])
            k, v = F.linear(source, weight).split(dim, dim=1)
        q, k, v = q.view(rows, *heads), k.view(-1, *heads), v.view(-1, *heads)
        message = linear_attention(q, k, v, self.eps, x_groups, source_groups, num_groups)
        message = self.norm1(self.merge(message.reshape(rows, dim)).float())
        # W1 [x ‖ m] = W1_x x + W1_m m: accumulate the second product instead of concatenating.
        w1 = self.mlp[0].weight
        hidden = torch.addmm(F.linear(x, w1[:, :dim]), message, w1[:, dim:].t())
        message = self.norm2(self.mlp[2](torch.relu(hidden)).float())
        return x + message
