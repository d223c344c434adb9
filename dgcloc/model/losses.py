"""Training losses (spec §3.1): OT negative log-likelihood and the weighted classifier BCE."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def assignment_mask(pairs: Tensor, num3d: int, num2d: int) -> Tensor:
    """GT mask G (M+1, N+1) from GT pairs (i3d, i2d) (spec §1.6).

    G[m, n] = 1 for every pair, G[m, N] = 1 for each unmatched 3D point, G[M, n] = 1 for each
    unmatched 2D point, G[M, N] = 0.
    """
    mask = torch.zeros(num3d + 1, num2d + 1, dtype=torch.bool, device=pairs.device)
    mask[pairs[:, 0], pairs[:, 1]] = True
    mask[:num3d, num2d] = ~mask[:num3d, :num2d].any(1)
    mask[num3d, :num2d] = ~mask[:num3d, :num2d].any(0)
    return mask


def ot_loss(log_scores: Tensor, mask: Tensor) -> Tensor:
    """−mean log P over the True entries of the GT mask, dustbin entries included.

    Takes log P straight from the log-domain Sinkhorn so that tiny plan entries cannot
    underflow to log(0). P is the joint plan (mass 1), so the loss has an offset ~log(M+N).
    """
    return -log_scores[mask].mean()


def balanced_ot_loss(log_scores: Tensor, mask: Tensor) -> Tensor:
    """0.5 · (−mean log P over the GT matches) + 0.5 · (−mean log P over the dustbin entries of
    both sides, averaged together), as LightGlue / glue-factory train.

    At localization's outlier ratios (85–95 % of the 2D side unmatched) more than 90 % of the
    reference loss's terms are dustbin terms, so sending everything to the dustbins is a cheap
    optimum; weighting the two kinds equally removes it. A sample without matches (or without
    dustbin entries) is scored on the other kind alone.
    """
    m, n = log_scores.shape[0] - 1, log_scores.shape[1] - 1
    positives = -log_scores[:m, :n][mask[:m, :n]]
    dustbins = -torch.cat([log_scores[:m, n][mask[:m, n]], log_scores[m, :n][mask[m, :n]]])
    if not len(positives):
        return dustbins.mean()
    if not len(dustbins):
        return positives.mean()
    return 0.5 * positives.mean() + 0.5 * dustbins.mean()


OT_LOSSES = {"reference": ot_loss, "balanced": balanced_ot_loss}


def classifier_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """BCE over the candidates with positives weighted by N_neg / N_pos; 0 without positives."""
    labels = labels.to(logits.dtype)
    positives = labels.sum()
    if positives == 0:
        return logits.sum() * 0.0
    weight = torch.where(labels > 0, (labels.numel() - positives) / positives, 1.0)
    return F.binary_cross_entropy_with_logits(logits, labels, weight=weight)

