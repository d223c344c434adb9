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
from ..options import COUNT, UNIT_INTERVAL, Bounds, bounded, check_fields
from . import register
from .base import DatabaseView, Matches2D3D, QueryView, match_each, merge_matches, strongest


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
    config = XFeatNNConfig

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
    # Its attention costs 40-70 ms per image pair on two CPU cores, growing with the square
    # of the keypoints: LighterGlue matches the query's strongest keypoints against the first
    # retrieved db images only. All 1,024 against 3 on the seven validation scenes (179
    # queries), each setting with its own verification rule: 80 % verified within (1 %, 2°),
    # no wrong pose accepted in the leave-one-scene-out check, against 0 % for 512 against 3,
    # whose fewer matches the rule refuses, and 76 % (with 3 cross-validated false accepts)
    # for every keypoint against all 10 images (docs/localization_benchmark.md,
    # "Verification with a margin").
    max_query_keypoints: int = bounded(1024, COUNT, "--max-query-keypoints")
    max_db_images: int = bounded(3, COUNT, "--max-db-images")

    def __post_init__(self) -> None:
        check_fields(self)


@register("lighterglue")
class LighterGlueMatcher:
    name = "lighterglue"
    needs_descriptors = True
    detector = "xfeat"
    config = LighterGlueConfig

    def __init__(self, min_confidence: float = 0.1, depth_confidence: float = 0.9,
                 max_query_keypoints: int = 1024, max_db_images: int = 3):
        from ..learned import lighterglue_model
        from .lightglue_one_to_many import OneToManyLightGlue

        self.conf = LighterGlueConfig(min_confidence, depth_confidence, max_query_keypoints,
                                      max_db_images)
        self.model = lighterglue_model()  # shared: its settings are set at every call
        self.glue = OneToManyLightGlue(self.model.net)

    def describe(self) -> dict:
        return {"name": self.name, **asdict(self.conf)}

    def match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D:
        """The query encoded once, then matched against each db image (one-to-many LightGlue,
        the network and weights of the wheel's LighterGlue)."""
        import torch

        database = [db for db in database[: self.conf.max_db_images] if len(db.point_index)]
        if len(query.keypoints) == 0 or not database:
            return Matches2D3D.empty()

        def tensors(keypoints, descriptors, size):
            return (torch.from_numpy(np.asarray(keypoints, np.float32))[None],
                    torch.from_numpy(np.asarray(descriptors, np.float32))[None],
                    torch.tensor(size, dtype=torch.float32)[None])

        glue = self.glue
        glue.net.conf.depth_confidence = self.conf.depth_confidence
        glue.net.conf.filter_threshold = self.conf.min_confidence
        keep = strongest(query, self.conf.max_query_keypoints)
        with torch.inference_mode():
            encoded = glue.encode_query(*tensors(query.keypoints[keep], query.descriptors[keep],
                                                 query.image_size))
            per_image = []
            for db in database:
                pair = glue.match(encoded, glue.encode(*tensors(db.keypoints, db.descriptors,
                                                                db.image_size)))
                per_image.append(Matches2D3D(keep[pair.query_index.numpy()],
                                             db.point_index[pair.db_index.numpy()],
                                             pair.scores.numpy().astype(np.float32)))
        return merge_matches(per_image)
