"""EdgeConv, the "self" layer of the local stage and the trunk of the coarse GCN (spec §2.5, §2.8).

The point×neighbour edge tensor is never formed: :func:`edge_block` computes the layer exactly
from per-point products and per-set statistics.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .graph import NeighbourGraph
from .segments import instance_norm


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
