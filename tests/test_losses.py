"""The balanced OT loss (issue 16): exact value on a hand-built mask, and its gradients."""

import math

import pytest
import torch

from dgcloc.model.losses import OT_LOSSES, assignment_mask, balanced_ot_loss, ot_loss


def hand_built() -> tuple[torch.Tensor, torch.Tensor]:
    """3 points × 4 keypoints: pairs (0, 1) and (2, 3); point 1 and keypoints 0, 2 unmatched."""
    mask = assignment_mask(torch.tensor([[0, 1], [2, 3]]), 3, 4)
    log_p = torch.log(torch.arange(1, 21, dtype=torch.float64).reshape(4, 5) / 210)
    return log_p.requires_grad_(), mask


def test_balanced_loss_by_hand():
    log_p, mask = hand_built()
    p = lambda i, j: math.log((5 * i + j + 1) / 210)  # noqa: E731
    positives = -(p(0, 1) + p(2, 3)) / 2
    dustbins = -(p(1, 4) + p(3, 0) + p(3, 2)) / 3  # point 1 → dustbin; keypoints 0, 2 → dustbin
    assert float(balanced_ot_loss(log_p, mask).detach()) == pytest.approx(
        0.5 * positives + 0.5 * dustbins)
    reference = -(p(0, 1) + p(2, 3) + p(1, 4) + p(3, 0) + p(3, 2)) / 5
    assert float(ot_loss(log_p, mask).detach()) == pytest.approx(reference)
    assert OT_LOSSES["balanced"] is balanced_ot_loss and OT_LOSSES["reference"] is ot_loss


def test_balanced_loss_gradients_reach_matches_and_dustbins():
    log_p, mask = hand_built()
    balanced_ot_loss(log_p, mask).backward()
    grad = log_p.grad
    assert grad[0, 1] == pytest.approx(-0.25) and grad[2, 3] == pytest.approx(-0.25)
    assert grad[1, 4] == pytest.approx(-1 / 6) and grad[3, 0] == pytest.approx(-1 / 6)
    assert int((grad != 0).sum()) == 5  # the five True entries of the mask, nothing else


def test_balanced_loss_without_matches_is_the_dustbin_mean():
    mask = assignment_mask(torch.zeros(0, 2, dtype=torch.long), 2, 3)
    log_p = torch.full((3, 4), math.log(0.1), dtype=torch.float64)
    assert float(balanced_ot_loss(log_p, mask)) == pytest.approx(-math.log(0.1))
