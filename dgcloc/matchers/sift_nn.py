"""Descriptor-based (DB) baseline: RootSIFT mutual nearest neighbours with Lowe's ratio test.

Each retrieved database image is matched separately (as hloc's pairwise matching),
only against its keypoints that carry a 3D point; results are merged per query.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..options import Bounds, bounded, check_fields
from ..pairs import rootsift
from . import register
from .base import DatabaseView, Matches2D3D, QueryView, match_each


@dataclass(frozen=True)
class SiftNNConfig:
    ratio_threshold: float = bounded(0.8, Bounds(low=0, high=1, low_open=True))
    mutual: bool = True

    def __post_init__(self) -> None:
        check_fields(self)


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, conf: SiftNNConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (i, j) and similarity of matches from RootSIFT descriptors a → b."""
    if len(desc_a) == 0 or len(desc_b) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    sim = rootsift(desc_a) @ rootsift(desc_b).T
    # For unit vectors, squared distance = 2 - 2 * similarity.
    dist2 = np.maximum(2.0 - 2.0 * sim, 0.0)
    best2 = np.argpartition(dist2, 1, axis=1)[:, :2]
    d_best = np.take_along_axis(dist2, best2, axis=1)
    swap = d_best[:, 1] < d_best[:, 0]
    nn = np.where(swap, best2[:, 1], best2[:, 0])
    d1, d2 = np.sort(d_best, axis=1).T
    keep = d1 < (conf.ratio_threshold**2) * d2
    if conf.mutual:
        keep &= dist2.argmin(axis=0)[nn] == np.arange(len(desc_a))
    i = np.flatnonzero(keep)
    return i, nn[i], sim[i, nn[i]].astype(np.float32)


@register("sift-nn")
class SiftNNMatcher:
    name = "sift-nn"
    needs_descriptors = True
    detector = "sift"  # RootSIFT: other descriptors are refused (match.check_detector)
    config = SiftNNConfig

    def __init__(self, ratio_threshold: float = 0.8, mutual: bool = True):
        self.conf = SiftNNConfig(ratio_threshold, mutual)

    def describe(self) -> dict:
        return {"name": self.name, **asdict(self.conf)}

    def _pair(self, query: QueryView, db: DatabaseView) -> Matches2D3D:
        i, j, score = match_descriptors(query.descriptors, db.descriptors, self.conf)
        return Matches2D3D(i, db.point_index[j], score)

    def match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D:
        return match_each(query, database, self._pair)
