"""LoFTR encoder layer with linear attention restricted to groups of rows (spec §2.8, §2.9).

It is the "cross" layer of the local stage and the layer of the hierarchical cluster attention;
a group is one sample (cross) or one k-means cluster (hierarchical).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .segments import CHUNK, Chunks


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
