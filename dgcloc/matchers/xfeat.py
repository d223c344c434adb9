"""Learned-descriptor baselines on XFeat features (``dgcloc[learned]``): mutual nearest
neighbours (``xfeat-nn``) and LighterGlue (``lighterglue``).

As ``sift-nn``, each retrieved database image is matched separately, against its keypoints
that carry a 3D point, and the results are merged per query. Both refuse features of another
detector (:func:`dgcloc.match.check_detector`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..learned import require_xfeat
from ..options import UNIT_INTERVAL, Bounds, bounded, check_fields
from . import register
from .base import DatabaseView, Matches2D3D, QueryView, match_each


@dataclass(frozen=True)
class XFeatNNConfig:
    # XFeat's own sparse matching: mutual nearest neighbours above cosine similarity 0.82
    min_similarity: float = bounded(0.82, Bounds(low=-1, high=1), "--min-similarity")

    def __post_init__(self) -> None:
        check_fields(self)


def mutual_nearest(desc_a: np.ndarray, desc_b: np.ndarray, min_similarity: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (i, j) and cosine similarity of mutual nearest neighbours a ↔ b."""
    if len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    sim = desc_a @ desc_b.T
    nn = sim.argmax(axis=1)
    i = np.arange(len(desc_a))
    keep = (sim.argmax(axis=0)[nn] == i) & (sim[i, nn] >= min_similarity)
    i = np.flatnonzero(keep)
    return i, nn[i], sim[i, nn[i]].astype(np.float32)


@register("xfeat-nn")
class XFeatNNMatcher:
    name = "xfeat-nn"
    needs_descriptors = True
    detector = "xfeat"

    def __init__(self, min_similarity: float = 0.82):
        require_xfeat()
        self.conf = XFeatNNConfig(min_similarity)

    def describe(self) -> dict:
        return {"name": self.name, **asdict(self.conf)}

    def _pair(self, query: QueryView, db: DatabaseView) -> Matches2D3D:
        i, j, score = mutual_nearest(query.descriptors, db.descriptors, self.conf.min_similarity)
        return Matches2D3D(i, db.point_index[j], score)

    def match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D:
        return match_each(query, database, self._pair)


@dataclass(frozen=True)
class LighterGlueConfig:
    min_confidence: float = bounded(0.1, UNIT_INTERVAL, "--min-confidence")  # the wheel's
    # LightGlue's early stopping: a pair stops after the layer where this fraction of its
    # points is confident (the checkpoint trains the confidence heads); -1: all 6 layers.
    # 0.9 on the validation scenes: the same queries within (1 %, 2°) as -1 with both
    # solvers, 10-30 % less matching time (docs/localization_benchmark.md)
    depth_confidence: float = bounded(0.9, Bounds(low=-1, high=1), "--depth-confidence")

    def __post_init__(self) -> None:
        check_fields(self)


@register("lighterglue")
class LighterGlueMatcher:
    name = "lighterglue"
    needs_descriptors = True
    detector = "xfeat"

    def __init__(self, min_confidence: float = 0.1, depth_confidence: float = 0.9):
        from ..learned import lighterglue_model

        self.conf = LighterGlueConfig(min_confidence, depth_confidence)
        self.model = lighterglue_model()  # shared: its settings are set at every call

    def describe(self) -> dict:
        return {"name": self.name, **asdict(self.conf)}

    def _pair(self, query: QueryView, db: DatabaseView) -> Matches2D3D:
        import torch

        if len(query.keypoints) == 0 or len(db.point_index) == 0:
            return Matches2D3D.empty()

        def side(keypoints, descriptors, size):
            return (torch.from_numpy(np.asarray(keypoints, np.float32))[None],
                    torch.from_numpy(np.asarray(descriptors, np.float32))[None],
                    torch.tensor(size, dtype=torch.float32)[None])

        k0, d0, s0 = side(query.keypoints, query.descriptors, query.image_size)
        k1, d1, s1 = side(db.keypoints, db.descriptors, db.image_size)
        self.model.net.conf.depth_confidence = self.conf.depth_confidence
        out = self.model({"keypoints0": k0, "keypoints1": k1, "descriptors0": d0,
                          "descriptors1": d1, "image_size0": s0, "image_size1": s1},
                         min_conf=self.conf.min_confidence)
        pairs = out["matches"][0].numpy().astype(np.int64)
        scores = out["scores"][0].numpy().astype(np.float32)
        return Matches2D3D(pairs[:, 0], db.point_index[pairs[:, 1]], scores)

    def match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D:
        return match_each(query, database, self._pair)
