"""What a matcher sees and returns."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class QueryView:
    """A query image: keypoints in pixels, undistorted bearings, colours, descriptors."""

    name: str
    keypoints: np.ndarray  # (N, 2) pixels, hloc convention
    bearings: np.ndarray  # (N, 2) undistorted normalised coordinates
    colors: np.ndarray  # (N, 3) uint8 RGB
    descriptors: np.ndarray | None  # (N, D): SIFT 128, XFeat 64
    image_size: tuple[int, int] | None = None  # (width, height)
    scores: np.ndarray | None = None  # (N,) detector scores, higher = stronger


@dataclass
class DatabaseView:
    """The 3D points one retrieved database image sees, tied to its keypoints."""

    name: str
    point_index: np.ndarray  # (K,) index into the map's points
    bearings: np.ndarray  # (K, 2) points in *this* db camera's frame, (x/z, y/z)
    colors: np.ndarray  # (K, 3) uint8 RGB of the 3D points
    descriptors: np.ndarray | None  # (K, D) descriptors of the db keypoints carrying them
    # With descriptors (matchers that need the db features): those keypoints in pixels and
    # the db image's (width, height), for matchers that also use positions (LighterGlue).
    keypoints: np.ndarray | None = None
    image_size: tuple[int, int] | None = None


@dataclass
class Matches2D3D:
    """Correspondences of one query: keypoint index ↔ map point index, with a score."""

    keypoint_index: np.ndarray  # (K,) int64
    point_index: np.ndarray  # (K,) int64
    scores: np.ndarray  # (K,) float32

    def __len__(self) -> int:
        return len(self.keypoint_index)

    @classmethod
    def empty(cls) -> Matches2D3D:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


class Matcher(Protocol):
    name: str
    needs_descriptors: bool

    def match(self, query: QueryView, database: Sequence[DatabaseView]) -> Matches2D3D: ...


def strongest(query: QueryView, count: int) -> np.ndarray:
    """Indices of the query's ``count`` highest-scoring keypoints, in their stored order; all
    of them for a view without detector scores (re-triangulation's image pairs)."""
    n = len(query.keypoints)
    if query.scores is None or count >= n:
        return np.arange(n)
    return np.sort(np.argsort(-query.scores, kind="stable")[:count])


def describe_matcher(matcher: Matcher) -> dict:
    """Name and settings (``describe()`` where the matcher has one), for provenance records."""
    describe = getattr(matcher, "describe", None)
    return describe() if callable(describe) else {"name": matcher.name}


def match_each(query: QueryView, database: Sequence[DatabaseView],
               match_pair: Callable[[QueryView, DatabaseView], Matches2D3D]) -> Matches2D3D:
    """Pairwise matching, as hloc's: each retrieved db image on its own, merged per query."""
    return merge_matches([match_pair(query, db) for db in database])


def merge_matches(per_image: Sequence[Matches2D3D]) -> Matches2D3D:
    """Merge-after-match (spec §1.4): union of pairs, keeping the max score of each
    (keypoint, point) pair. A keypoint may end up matched to several 3D points."""
    per_image = [m for m in per_image if len(m)]
    if not per_image:
        return Matches2D3D.empty()
    kp = np.concatenate([m.keypoint_index for m in per_image])
    pt = np.concatenate([m.point_index for m in per_image])
    sc = np.concatenate([m.scores for m in per_image])
    order = np.lexsort((-sc, pt, kp))
    kp, pt, sc = kp[order], pt[order], sc[order]
    first = np.ones(len(kp), bool)
    first[1:] = (kp[1:] != kp[:-1]) | (pt[1:] != pt[:-1])
    return Matches2D3D(kp[first], pt[first], sc[first].astype(np.float32))
