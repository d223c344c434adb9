"""Lloyd k-means with the reference's seeding and empty-cluster rules (spec §2.3, §2.4).

Many independent problems (one per point set, or one per hierarchical group) run at once:
each row carries a group id, and every group has its own k centres.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .segments import CHUNK, Chunks


def first_rows_per_group(groups: Tensor, num_groups: int, k: int) -> tuple[Tensor, Tensor]:
    """Rows that are among the first ``k`` (in ascending row order) of their group.

    Returns ``(rows, slot)``: the row indices and their rank inside the group (< k).
    """
    order = torch.argsort(groups, stable=True)
    counts = torch.bincount(groups, minlength=num_groups)
    starts = torch.cumsum(counts, 0) - counts
    sorted_groups = groups[order]
    rank = torch.arange(groups.numel(), device=groups.device) - starts[sorted_groups]
    keep = rank < k
    return order[keep], rank[keep]


# Inputs up to this width use direct differences Σ(x − c)², as the reference's pykeops kernel
# does; wider ones (the 256-d hierarchical features) use |x|² − 2x·c + |c|² with a matmul.
_DIRECT_MAX_DIM = 8


def kmeans(x: Tensor, groups: Tensor, num_groups: int, k: int, iters: int) -> tuple[Tensor, Tensor]:
    """Cluster the rows of each group into ``k`` clusters.

    Seeds are each group's first ``k`` rows, so the result depends on the row order exactly as
    the reference's does. Groups with fewer than ``k`` rows get dead (NaN) seeds for the missing
    clusters. A cluster that becomes empty gets a NaN centre (0/0) and, because NaN distances are
    masked to +inf, stays dead; after the last update NaN centres are replaced by -1.

    For wide inputs the matmul form of the distance avoids materialising the
    (P, k, D) differences; its float32 error (~1e-6 relative for these features) is far below
    the assignment gaps seen in practice (the fixture minimum is 6.8e-5 relative).

    Returns ``labels`` (P,) in [0, k) from the last assignment and ``centres`` (G, k, D) after the
    last update. Runs in float32 without autograd: it only makes discrete decisions.
    """
    with (
        torch.no_grad(),
        torch.autocast(x.device.type, enabled=False),
        torch.profiler.record_function("dgcgnn.kmeans"),
    ):
        x = x.detach().float()
        dim = x.shape[1]
        rows, slot = first_rows_per_group(groups, num_groups, k)
        centres = x.new_full((num_groups * k, dim), float("nan"))
        centres[groups[rows] * k + slot] = x[rows]
        centres = centres.view(num_groups, k, dim)
        labels = torch.zeros_like(groups)
        base = groups * k
        direct = dim <= _DIRECT_MAX_DIM
        if not direct:
            chunks = Chunks(groups, num_groups, CHUNK)
            x_chunks = chunks.gather(x)
            x_sq = x.square().sum(1, keepdim=True)
        for _ in range(iters):
            if direct:
                dist = (x[:, None, :] - centres[groups]).square_().sum(-1)
            else:
                dots = torch.bmm(x_chunks, centres[chunks.group].transpose(1, 2))
                dist = torch.add(x_sq, dots[chunks.row_chunk, chunks.row_slot], alpha=-2)
                dist += centres.square().sum(-1)[groups]
            labels = dist.nan_to_num_(nan=float("inf")).argmin(1)
            flat = base + labels
            sums = x.new_zeros(num_groups * k, dim).index_add_(0, flat, x)
            count = torch.bincount(flat, minlength=num_groups * k).to(x.dtype)
            centres = sums.div_(count[:, None]).view(num_groups, k, dim)
        return labels, torch.nan_to_num(centres, nan=-1.0)


class KMeans(nn.Module):
    """:func:`kmeans` with a fixed number of clusters and iterations. A module, so that forward
    hooks see its labels and centres."""

    def __init__(self, k: int, iters: int) -> None:
        super().__init__()
        self.k = k
        self.iters = iters

    def forward(self, x: Tensor, groups: Tensor, num_groups: int) -> tuple[Tensor, Tensor]:
        return kmeans(x, groups, num_groups, self.k, self.iters)


def cluster_mean(x: Tensor, cluster: Tensor, num_clusters: int) -> Tensor:
    """Mean of the rows of each cluster, (num_clusters, C); empty clusters give the zero vector."""
    sums = x.new_zeros(num_clusters, x.shape[1]).index_add_(0, cluster, x)
    count = torch.bincount(cluster, minlength=num_clusters).clamp(min=1).to(x.dtype)
    return sums / count[:, None]
