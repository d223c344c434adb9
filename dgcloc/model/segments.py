"""Packed point sets: several variable-size sets stored back to back in one (P, C) tensor.

Every per-point layer is then one matmul over all sets (no padding, no wasted rows), while
instance norm, k-means and attention reduce per set. The reference runs one sample at a time;
packing is what lets one forward match a query against its top-k database images.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


class Segments:
    """Row layout of a packed tensor: set ``s`` occupies rows ``starts[s] : starts[s] + n_s``."""

    def __init__(self, lengths: Sequence[int], device: torch.device | str = "cpu") -> None:
        self.lengths = [int(n) for n in lengths]
        self.num = len(self.lengths)
        self.total = sum(self.lengths)
        self.device = torch.device(device)
        self.lengths_t = torch.tensor(self.lengths, dtype=torch.long, device=self.device)
        self.starts_t = torch.cumsum(self.lengths_t, 0) - self.lengths_t
        self.starts = [int(s) for s in self.starts_t.tolist()]
        self.ids = torch.repeat_interleave(
            torch.arange(self.num, device=self.device), self.lengths_t, output_size=self.total
        )
        # Equal-length sets reduce and broadcast through a (S, L, C) view, without slicing.
        self.uniform = self.num > 0 and min(self.lengths) == max(self.lengths) > 0

    def sum(self, x: Tensor) -> Tensor:
        """(P, C) -> (S, C) per-set sums."""
        if self.uniform:
            return x.reshape(self.num, -1, *x.shape[1:]).sum(1)
        # A few contiguous column sums beat one index_add by far on CPU.
        return torch.stack([part.sum(0) for part in x.split(self.lengths)])

    def mean(self, x: Tensor) -> Tensor:
        """(P, C) -> (S, C) per-set means; empty sets give 0."""
        if self.uniform:
            return x.reshape(self.num, -1, *x.shape[1:]).mean(1)
        count = self.lengths_t.clamp(min=1).to(x.dtype)
        return self.sum(x) / count.view(-1, *([1] * (x.dim() - 1)))

    def weighted_sum(self, x: Tensor, weight: Tensor) -> Tensor:
        """(P, C), (P,) -> (S, C): Σ_i w_i x_i per set, as matrix-vector products (one pass)."""
        if self.uniform:
            sets = x.view(self.num, -1, x.shape[1])
            return torch.bmm(weight.view(self.num, 1, -1).to(x.dtype), sets).squeeze(1)
        pairs = zip(x.split(self.lengths), weight.to(x.dtype).split(self.lengths), strict=True)
        return torch.stack([w @ part for part, w in pairs])

    def broadcast(self, stats: Tensor) -> Tensor:
        """(S, ...) -> (P, ...): every row gets its set's value (for small per-row data)."""
        if self.num == 1:
            return stats.expand(self.total, *stats.shape[1:])
        return stats.repeat_interleave(self.lengths_t, dim=0, output_size=self.total)

    def affine(self, x: Tensor, shift: Tensor | None, scale: Tensor | None = None) -> Tensor:
        """(x − shift[s]) · scale[s] per set for (S, C) stats, without a (P, C) copy of them."""
        if self.uniform or self.num == 1:
            sets = x.view(self.num, -1, x.shape[1])
            return _affine(sets, _rows(shift), _rows(scale)).view(x.shape)
        parts = x.split(self.lengths)
        shifts = shift.unbind() if shift is not None else [None] * self.num
        scales = scale.unbind() if scale is not None else [None] * self.num
        return torch.cat([_affine(*args) for args in zip(parts, shifts, scales, strict=True)])

    def local_index(self) -> Tensor:
        """Row index within its own set, (P,)."""
        return torch.arange(self.total, device=self.device) - self.starts_t[self.ids]

    def split(self, x: Tensor) -> list[Tensor]:
        """Per-set views of a packed tensor."""
        return list(x.split(self.lengths))


# Rows per chunk for group-wise matmuls: small enough that padding the last chunk of every
# group wastes little, large enough for efficient batched matmuls.
CHUNK = 64


class Chunks:
    """Rows sorted by group and cut into fixed-size chunks that never straddle two groups."""

    def __init__(self, groups: Tensor, num_groups: int, size: int) -> None:
        rows = groups.numel()
        order = torch.argsort(groups, stable=True)
        counts = torch.bincount(groups, minlength=num_groups)
        per_group = torch.div(counts + size - 1, size, rounding_mode="floor")
        first_chunk = torch.cumsum(per_group, 0) - per_group
        rank = torch.arange(rows, device=groups.device)
        rank = rank - (torch.cumsum(counts, 0) - counts)[groups[order]]
        chunk = torch.empty_like(groups)
        chunk[order] = first_chunk[groups[order]] + torch.div(rank, size, rounding_mode="floor")
        slot = torch.empty_like(groups)
        slot[order] = rank % size
        num_chunks = int(per_group.sum())
        self.index = groups.new_full((num_chunks, size), rows)  # padding points at a zero row
        self.index[chunk, slot] = torch.arange(rows, device=groups.device)
        self.group = torch.repeat_interleave(
            torch.arange(num_groups, device=groups.device), per_group, output_size=num_chunks
        )
        self.row_chunk = chunk
        self.row_slot = slot

    def gather(self, x: Tensor) -> Tensor:
        """(P, ...) -> (chunks, size, ...), zero-padded."""
        padded = torch.cat([x, x.new_zeros((1, *x.shape[1:]))])
        return padded[self.index]


def _rows(stats: Tensor | None) -> Tensor | None:
    return None if stats is None else stats[:, None]


def _affine(x: Tensor, shift: Tensor | None, scale: Tensor | None) -> Tensor:
    out = x - shift if shift is not None else x
    return out * scale if scale is not None else out


def instance_norm(x: Tensor, segs: Segments, eps: float) -> Tensor:
    """InstanceNorm1d without affine/running stats, per set and channel (biased variance).

    Two passes (mean, then mean squared deviation) as torch's InstanceNorm; the one-pass
    fused kernels (batch_norm, channels-last group_norm) lose 1e-5 to 1e-3 to cancellation on
    these activations. Statistics are float32 even under bf16 autocast.
    """
    x = x.float()
    centred = segs.affine(x, segs.mean(x))
    scale = torch.rsqrt(segs.mean(centred.square()) + eps)
    return segs.affine(centred, None, scale)
