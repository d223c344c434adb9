"""Candidate matches from the transport plan (spec §2.11, reference `mutual_assignment`)."""

from __future__ import annotations

import torch
from torch import Tensor


def mutual_candidates(scores: Tensor, rows: Tensor, cols: int, fallback: int) -> Tensor:
    """Mutual nearest neighbours of the plan without its dustbins.

    ``scores`` (B, R, N + 1) with sample b's real rows ``[0, rows[b])`` (the batch layout of
    :func:`~dgcloc.model.sinkhorn.log_sinkhorn`). A sample with at most ``fallback`` mutual pairs
    uses the union of its row-wise and column-wise argmax pairs instead. Dustbin mass is ignored.

    Returns (K, 3) int64 rows ``(b, i3d, i2d)``, per sample in row-major order (``torch.where``
    order, as the reference feeds its classifier). Ties resolve to the lowest index.
    """
    batch, height = scores.shape[:2]
    if cols == 0 or height <= 1:
        return scores.new_zeros((0, 3), dtype=torch.long)
    plan = scores[:, :-1, :cols]
    m_max = plan.shape[1]
    index = torch.arange(m_max, device=scores.device)
    valid = index[None, :] < rows[:, None]
    if not bool(valid.all()):
        plan = plan.masked_fill(~valid[:, :, None], float("-inf"))
    # max(dim).indices is the first maximum, like argmax, and faster across rows.
    row_best = plan.max(2).indices  # (B, M): best 2D point of each 3D point
    col_best = plan.max(1).indices  # (B, N): best 3D point of each 2D point
    mutual = (col_best.gather(1, row_best) == index) & valid
    few = mutual.sum(1) <= fallback
    b, m = (mutual & ~few[:, None]).nonzero(as_tuple=True)
    pairs = torch.stack([b, m, row_best[b, m]], 1)
    if not bool(few.any()):
        return pairs
    # Union of row-wise and column-wise argmax pairs for the samples with few mutual pairs,
    # merged with the others in (b, i3d, i2d) order through a sorted unique key.
    rb, rm = (valid & few[:, None]).nonzero(as_tuple=True)
    cb, cn = ((rows > 0) & few)[:, None].expand(batch, cols).nonzero(as_tuple=True)
    firsts = torch.cat([pairs, torch.stack([rb, rm, row_best[rb, rm]], 1)])
    seconds = torch.stack([cb, col_best[cb, cn], cn], 1)
    keys = _key(torch.cat([firsts, seconds]), m_max, cols).unique(sorted=True)
    return torch.stack([keys // (m_max * cols), keys // cols % m_max, keys % cols], 1)


def _key(pairs: Tensor, m_max: int, cols: int) -> Tensor:
    return (pairs[:, 0] * m_max + pairs[:, 1]) * cols + pairs[:, 2]
