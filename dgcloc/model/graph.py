"""kNN graphs for the EdgeConv layers (spec §2.5, §2.8).

Distances follow the reference's ``square_distance`` (−2xᵀy + |x|² + |y|², clamped at 1e-12,
float32) and neighbours its ``topk(k+1, smallest)`` with column 0 dropped, so near-ties resolve
the same way as in the authors' code.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .segments import Segments


def square_distance(src: Tensor, dst: Tensor, clamp: float) -> Tensor:
    """(..., N, D), (..., M, D) -> (..., N, M) squared distances, reference formula and order.

    In-place after the matmul (same arithmetic, fewer big temporaries); not differentiable.
    """
    dist = torch.matmul(src, dst.transpose(-1, -2)).mul_(-2)
    dist += torch.sum(src**2, dim=-1)[..., :, None]
    dist += torch.sum(dst**2, dim=-1)[..., None, :]
    return dist.clamp_(min=clamp)


def pad_segments(x: Tensor, segs: Segments) -> tuple[Tensor, Tensor]:
    """Packed (P, D) -> padded (S, L, D) with L the longest set, plus the (S, L) validity mask."""
    longest = max(segs.lengths, default=0)
    local = segs.local_index()
    out = x.new_zeros(segs.num, longest, x.shape[1])
    out[segs.ids, local] = x
    mask = torch.zeros(segs.num, longest, dtype=torch.bool, device=x.device)
    mask[segs.ids, local] = True
    return out, mask


class NeighbourGraph:
    """Directed kNN graph over packed rows: row i's neighbours are ``nbr[i, :k_i]``.

    Slots past ``k_i`` (only in sets with at most k points) repeat the first neighbour, which
    leaves a max unchanged, and carry weight 0 so that sums ignore them.
    """

    def __init__(self, local: Tensor, k: Tensor, segs: Segments) -> None:
        self.local = local
        self.k = k
        self.segs = segs
        self.nbr = local + segs.starts_t[segs.ids][:, None]
        self.nbr_slots = self.nbr.t().contiguous()  # (k, P): one gather index per slot
        slots = torch.arange(local.shape[1], device=local.device)
        valid = slots[None, :] < k[:, None]
        self.weight = None if bool(valid.all()) else valid.float()
        self.in_degree = torch.bincount(self.nbr[valid], minlength=segs.total).float()
        self.edges = segs.sum(k.float()[:, None]).squeeze(1)

    def select(self, rows: Tensor, segs: Segments) -> NeighbourGraph:
        """The same graph for a re-packed layout whose row r copies old row ``rows[r]``.

        Rows must keep their set's internal order, so local neighbour indices stay valid.
        """
        return NeighbourGraph(self.local[rows], self.k[rows], segs)


def knn_graph(coords: Tensor, segs: Segments, k: int, clamp: float) -> NeighbourGraph:
    """kNN within each set, k_s = min(k, n_s − 1); a single point is its own neighbour."""
    with torch.no_grad(), torch.autocast(coords.device.type, enabled=False):
        padded, mask = pad_segments(coords.detach().float(), segs)
        longest = padded.shape[1]
        k_max = max(min(k, longest - 1), 1)
        dist = square_distance(padded, padded, clamp)
        if not bool(mask.all()):
            dist.masked_fill_(~mask[:, None, :], float("inf"))
        if longest > 1:
            idx = dist.topk(k_max + 1, dim=-1, largest=False, sorted=True).indices[..., 1:]
        else:
            idx = torch.zeros(segs.num, longest, 1, dtype=torch.long, device=coords.device)
        local = idx[segs.ids, segs.local_index()]
        k_set = (segs.lengths_t - 1).clamp(min=1, max=k)
        k_row = k_set[segs.ids]
        singles = (segs.lengths_t == 1)[segs.ids]
        local[singles] = 0
        slots = torch.arange(k_max, device=coords.device)
        local = torch.where(slots[None, :] < k_row[:, None], local, local[:, :1])
        return NeighbourGraph(local, k_row, segs)
