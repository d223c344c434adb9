"""Outlier-rejection classifier on the candidate matches (spec §2.12, `MatchCls2D3D`)."""

from __future__ import annotations

from torch import Tensor, nn

from .config import DGCGNNConfig
from .encoders import PointResNet
from .segments import Segments


class MatchClassifier(nn.Module):
    """PointResNet over the candidate set of each sample on [f2d ‖ f3d], then a linear logit.

    Instance norm runs over one sample's candidates. The reference duplicates a lone candidate
    so that InstanceNorm has two elements; with a hand-written norm a single element already
    normalises to the same 0, so no duplication is needed.
    """

    def __init__(self, cfg: DGCGNNConfig) -> None:
        super().__init__()
        self.encoder = PointResNet(
            2 * cfg.desc_dim, cfg.classifier_dim, cfg.classifier_blocks, cfg.instance_norm_eps
        )
        self.head = nn.Linear(cfg.classifier_dim, 1)

    def forward(self, pairs: Tensor, segs: Segments) -> Tensor:
        """(K, 2C) candidate features -> (K,) inlier logits."""
        return self.head(self.encoder(pairs, segs)).float().squeeze(1)
