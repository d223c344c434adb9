"""The pose confidence: the logistic fit, the reliability bins, the shipped model's ranking."""

import numpy as np
import pytest

from dgcloc import confidence
from dgcloc.verification import Verification


def support(inliers, rival, coverage=0.4, ratio=0.5, images=5, apart=1e-3):
    return Verification(num_inliers=inliers, inlier_ratio=ratio, coverage=coverage,
                        support_images=images, rival_inliers=rival, solver_apart=apart)


def test_fit_recovers_a_known_logistic_model(rng):
    x = rng.normal(size=(4000, 2))
    truth = np.array([2.0, -1.0])
    right = rng.random(4000) < 1 / (1 + np.exp(-(0.5 + x @ truth)))
    model = confidence.fit(x, right, l2=0.0)
    assert np.allclose(model.weights, truth, atol=0.2) and abs(model.bias - 0.5) < 0.2
    with pytest.raises(ValueError, match="both right and wrong"):
        confidence.fit(x[:3], np.ones(3, bool))


def test_reliability_bins_by_hand():
    mean, fraction, counts = confidence.reliability(
        np.array([0.05, 0.15, 0.12, 0.95, 1.0]), np.array([False, True, False, True, True]),
        bins=10)
    assert counts.tolist() == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert fraction[1] == 0.5 and fraction[9] == 1.0 and np.isnan(fraction[2])
    assert mean[1] == pytest.approx(0.135)


def test_the_shipped_model_ranks_strong_support_above_chance_support():
    """A pose of 200 inliers with a weak rival, on which the two solvers agree, outranks one of
    5 inliers with an equal rival that the other solver puts elsewhere, and one of 40 inliers
    whose rival is nearly as strong sits in between; disagreement alone lowers a score."""
    strong, ambiguous = support(200, 20, apart=5e-4), support(40, 36, apart=0.01)
    chance = support(5, 5, coverage=0.05, apart=0.5)
    assert confidence.MODEL(support(200, 20, apart=0.05)) < confidence.MODEL(strong)
    scores = [confidence.MODEL(v) for v in (strong, ambiguous, chance)]
    assert scores[0] > scores[1] > scores[2]
    assert scores[0] > 0.8 and scores[2] < 0.3
    assert confidence.pose_confidence(None) is None
