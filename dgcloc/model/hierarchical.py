"""Hierarchical cluster attention (spec §2.9, reference `Hier_Matcher`).

Per sample, the joint [2D; 3D] features are clustered into 4 groups; every group with more than
20 members runs a LoFTR self-attention layer (``level1``), is split into 2 sub-groups by k-means
on the updated features, and each sub-group runs a second layer (``level2``). Smaller groups pass
through unchanged. All groups of all samples are processed at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import DGCGNNConfig
from .kmeans import kmeans
from .linear_attention import LoFTRLayer
from .segments import Segments


@dataclass
class HierarchicalOutput:
    """Result plus the reference's recorded intermediates (joint row order)."""

    features: Tensor  # (P, C)
    level1_labels: Tensor  # (P,) in [0, 4)
    level1_out: Tensor  # (P, C): level-1 attention output, input rows for skipped groups
    level2_labels: Tensor  # (P,) in [0, 2), -1 in skipped groups


class HierarchicalAttention(nn.Module):
    """Two shared LoFTR self-attention layers on k-means groups of the joint feature set."""

    def __init__(self, cfg: DGCGNNConfig) -> None:
        super().__init__()
        self.cfg = cfg
        dim = cfg.desc_dim
        self.level1 = LoFTRLayer(dim, cfg.num_heads, cfg.linear_attention_eps)
        self.level2 = LoFTRLayer(dim, cfg.num_heads, cfg.linear_attention_eps)

    def forward(self, x: Tensor, segs: Segments) -> HierarchicalOutput:
        """x: joint features packed per sample as [2D rows; 3D rows] (segments = samples)."""
        cfg = self.cfg
        k1, k2 = cfg.hier_groups
        labels1, _ = kmeans(x, segs.ids, segs.num, k1, cfg.kmeans_iters)
        group = segs.ids * k1 + labels1
        num_groups = segs.num * k1
        active = torch.bincount(group, minlength=num_groups)[group] >= cfg.hier_min_group
        # Skipped groups are tiny (<= 20 rows each), so running them through the layer and then
        # discarding the result is cheaper than compacting the active rows.
        x1 = torch.where(active[:, None], self.level1(x, x, group, group, num_groups), x)
        labels2 = torch.full_like(labels1, -1)
        rows = active.nonzero().squeeze(1)
        sub, _ = kmeans(x1[rows], group[rows], num_groups, k2, cfg.kmeans_iters)
        labels2[rows] = sub
        # Rows of skipped groups share one extra group so they cannot leak into a real one.
        trash = num_groups * k2
        sub_group = torch.where(active, group * k2 + labels2, trash)
        x2 = self.level2(x1, x1, sub_group, sub_group, trash + 1)
        out = torch.where(active[:, None], x2, x1)
        return HierarchicalOutput(out, labels1, x1, labels2)
