"""The DGC-GNN matcher in the pipeline: bearings + colours in, classified matches out.

2D side: the query's undistorted bearings (keypoints are already in the reference's
lexicographic order, spec §1.1); 3D side: each retrieved db image's points as bearings in
*that* image's frame (§1.2). Colours are mapped to [-1, 1] (§1.3). Two merge modes (§1.4):

* ``after`` (default, the localization protocol): each db image is matched separately
  against the full query; a (3D, 2D) pair keeps its best classifier probability; pairs
  above the threshold become matches, so a keypoint may match several 3D points.
* ``before``: the db images' points are pooled first (first occurrence in retrieval
  order wins, then sorted by point id) and matched once.

A db image (after) or the pooled set (before) with fewer than ``min_points`` 3D points is
skipped; more than ``max_points`` are randomly subsampled with a fixed seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DgclocError
from ..layout import default_weights
from ..model.config import MATCH_THRESHOLD
from ..options import COUNT, NON_NEGATIVE_INT, UNIT_INTERVAL, bounded, check_fields
from ..provenance import file_digest
from . import register
from .base import DatabaseView, Matches2D3D, QueryView, merge_matches, strongest

MERGE_MODES = ("after", "before")


@dataclass(frozen=True)
class DGCGNNMatcherConfig:
    weights: Path | None = None
    merge: Literal["after", "before"] = "after"
    threshold: float = bounded(MATCH_THRESHOLD, UNIT_INTERVAL, "--match-threshold")
    min_points: int = bounded(10, COUNT)
    max_points: int = bounded(1024, COUNT)
    # the query's strongest N keypoints go in (all of them by default, as in training)
    max_query_keypoints: int = bounded(1024, COUNT, "--max-query-keypoints")
    # the first N retrieved images are matched (all of the top-k by default)
    max_db_images: int = bounded(10, COUNT, "--max-db-images")
    seed: int = bounded(933, NON_NEGATIVE_INT)  # the reference's evaluation seed
    bf16: bool = False

    def __post_init__(self) -> None:
        if self.merge not in MERGE_MODES:
            raise DgclocError(f"--merge must be 'after' or 'before', got {self.merge!r}")
        check_fields(self)

    @property
    def weights_path(self) -> Path:
        """The weights file the matcher loads (the shipped one when none is given)."""
        return self.weights if self.weights is not None else default_weights()


def colors_to_unit(rgb: np.ndarray) -> np.ndarray:
    """uint8 RGB → [-1, 1], as the reference's data loader (c / 255 * 2 - 1)."""
    return (np.asarray(rgb, np.float64) / 255.0 * 2.0 - 1.0).astype(np.float32)


def pool_points(database: Sequence[DatabaseView]) -> DatabaseView:
    """Merge-before-match (spec §1.4): the retrieved images' points as one set, each point's
    bearing from the highest-ranked image that sees it (first occurrence), sorted by point."""
    points = np.concatenate([d.point_index for d in database])
    _, first = np.unique(points, return_index=True)  # sorted by point, first occurrence
    stack = {k: np.concatenate([getattr(d, k) for d in database])
             for k in ("bearings", "colors")}
    return DatabaseView("+".join(d.name for d in database), points[first],
                        stack["bearings"][first], stack["colors"][first], None)


@register("dgcgnn")
class DGCGNNMatcher:
    name = "dgcgnn"
    needs_descriptors = False
    config = DGCGNNMatcherConfig

    def __init__(self, weights: str | Path | None = None, merge: str = "after",
                 threshold: float = MATCH_THRESHOLD, bf16: bool = False, **options):
        from ..model import load_matcher, read_adaptation, weights_detector

        self.conf = DGCGNNMatcherConfig(
            weights=Path(weights) if weights is not None else None, merge=merge,
            threshold=threshold, bf16=bf16, **options,
        )
        self.model = load_matcher(self.conf.weights_path)
        self.adaptation = read_adaptation(self.conf.weights_path)
        # the keypoints the weights were trained on (``sift+xfeat``…; None: not known)
        self.trained_detector = weights_detector(self.conf.weights_path)

    def describe(self) -> dict:
        """Settings and the weights' content digest (not their path, which may move)."""
        settings = {k: v for k, v in asdict(self.conf).items() if k != "weights"}
        described = {"name": self.name, **settings,
                     "weights_sha256": file_digest(self.conf.weights_path)}
        if self.adaptation is not None:  # only then: other fingerprints stay as they were
            described["adapted_to_map"] = self.adaptation["map"]
        return described

    def _subsample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        if n <= self.conf.max_points:
            return np.arange(n)
        return np.sort(rng.choice(n, self.conf.max_points, replace=False))

    def match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D:
        import torch  # here, so that importing the matcher's config needs no torch

        with torch.inference_mode():
            return self._match(query, database)

    def _match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D:
        import torch

        rng = np.random.default_rng(self.conf.seed)
        database = list(database)[: self.conf.max_db_images]
        sets = [pool_points(database)] if self.conf.merge == "before" and database else database
        if len(query.keypoints) == 0:
            return Matches2D3D.empty()
        device = next(self.model.parameters()).device
        keep2d = strongest(query, self.conf.max_query_keypoints)
        pts2d = torch.as_tensor(query.bearings[keep2d], dtype=torch.float32, device=device)
        col2d = torch.as_tensor(colors_to_unit(query.colors[keep2d]), device=device)
        kept = [(db, self._subsample(len(db.point_index), rng)) for db in sets
                 if len(db.point_index) >= self.conf.min_points]
        if not kept:
            return Matches2D3D.empty()
        pts3d = [torch.as_tensor(db.bearings[k], dtype=torch.float32, device=device)
                 for db, k in kept]
        col3d = [torch.as_tensor(colors_to_unit(db.colors[k]), device=device) for db, k in kept]
        # All retrieved db images of the query in one batched forward (same 2D side).
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.conf.bf16):
            outputs = self.model.forward_batch(pts2d, col2d, pts3d, col3d,
                                               match_threshold=self.conf.threshold)
        per_image = []
        for (db, keep), out in zip(kept, outputs, strict=True):
            i3d, i2d = out["matches"].cpu().numpy().T
            per_image.append(Matches2D3D(keep2d[i2d].astype(np.int64), db.point_index[keep][i3d],
                                         out["match_scores"].float().cpu().numpy()))
        return merge_matches(per_image)
