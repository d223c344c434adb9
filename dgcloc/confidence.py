"""How likely an estimated pose is to be right: one number from its verification support.

Verification (:mod:`dgcloc.verification`) accepts or refuses; a user ranking poses, or choosing
a threshold of their own, needs a score. This is a logistic model on the support statistics
every pose log records, fitted on the validation poses of every matcher of the localization
benchmark (``pipelines/localization_benchmark/tune_verification.py``), where "right" means
within (5 % of the scene depth, 10°). Its reliability on the evaluation scenes (the fraction of
right poses per confidence bin) is in docs/localization_benchmark.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .verification import Verification

FEATURES = ("log inliers", "inlier ratio", "coverage", "rival ratio", "log supporting images",
            "log solvers apart")


def features(verifications: Sequence[Verification]) -> np.ndarray:
    """The model's inputs, one row per pose (columns :data:`FEATURES`)."""
    if not verifications:
        return np.zeros((0, len(FEATURES)))
    return np.array([[np.log1p(v.num_inliers), v.inlier_ratio, v.coverage,
                      min(v.rival_ratio, 1.0), np.log1p(v.support_images),
                      np.log10(np.clip(v.solver_apart, 1e-4, 1.0))]
                     for v in verifications], dtype=float)


@dataclass(frozen=True)
class ConfidenceModel:
    """``p(right) = sigmoid(bias + weights · features)``."""

    weights: tuple[float, ...]
    bias: float

    def predict(self, x: np.ndarray) -> np.ndarray:
        z = self.bias + np.asarray(x, float) @ np.asarray(self.weights)
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def __call__(self, verification: Verification) -> float:
        return float(self.predict(features([verification]))[0])


def fit(x: np.ndarray, right: np.ndarray, l2: float = 1e-2,
        iterations: int = 100) -> ConfidenceModel:
    """Logistic regression by Newton's method, with a small ridge on the weights (not the bias)
    so that a separable training set still gives finite weights."""
    x = np.asarray(x, float)
    y = np.asarray(right, float)
    if len(x) == 0 or y.min() == y.max():
        raise ValueError("fitting a confidence needs both right and wrong poses")
    design = np.c_[np.ones(len(x)), x]
    ridge = np.diag([0.0] + [l2 * len(x)] * x.shape[1])
    beta = np.zeros(design.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(design @ beta, -50, 50)))
        gradient = design.T @ (p - y) + ridge @ beta
        hessian = (design * (p * (1 - p))[:, None]).T @ design + ridge
        step = np.linalg.solve(hessian + 1e-9 * np.eye(len(beta)), gradient)
        beta -= step
        if np.abs(step).max() < 1e-10:
            break
    return ConfidenceModel(tuple(float(b) for b in beta[1:]), float(beta[0]))


def reliability(confidence: np.ndarray, right: np.ndarray,
                bins: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per bin of confidence (``bins`` equal widths over [0, 1]): its mean confidence, the
    fraction of right poses in it and its count (NaN where a bin is empty)."""
    confidence, right = np.asarray(confidence, float), np.asarray(right, bool)
    index = np.clip((confidence * bins).astype(int), 0, bins - 1)
    counts = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(index, confidence, minlength=bins) / counts
        fraction = np.bincount(index, right.astype(float), minlength=bins) / counts
    return mean, fraction, counts


# Fitted on the validation poses of every matcher and both solvers (tune_verification.py).
MODEL = ConfidenceModel(weights=(0.8596, 0.3185, 0.2461, -0.4473, 0.0459, -1.4787),
                        bias=-4.9081)


def pose_confidence(verification: Verification | None) -> float | None:
    """The confidence of a pose with this support (None: no pose was estimated)."""
    return None if verification is None else round(MODEL(verification), 4)
