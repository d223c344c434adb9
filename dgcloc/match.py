"""Stage 4 — 2D-3D matching of each query against the points of its retrieved db images."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from rich.progress import track

from . import matchers
from .errors import DgclocError
from .geometry import Camera
from .io.atomic import atomic_path
from .io.features import Features, open_h5, read_features, read_features_many
from .io.matches import QueryMatches, write_query_matches
from .matchers.base import DatabaseView, Matcher, QueryView
from .scene_map import SceneMap


def query_view(name: str, features: Features, camera: Camera) -> QueryView:
    return QueryView(
        name=name,
        keypoints=features.keypoints,
        bearings=camera.bearings(features.keypoints),
        colors=features.colors,
        descriptors=features.descriptors,
    )


def database_views(
    scene_map: SceneMap,
    db_names: Sequence[str],
    db_features: Mapping[str, Features] | None,
) -> list[DatabaseView]:
    """3D points of each db image as bearings in that image's own frame (spec §0.1)."""
    views = []
    for name in db_names:
        index = scene_map.image_index(name)
        keypoint_index, point_index = scene_map.observations(index)
        points_cam = scene_map.cam_from_world(index).transform(scene_map.xyz[point_index])
        descriptors = None
        if db_features is not None:
            desc = db_features[name].descriptors
            if desc is None:
                raise DgclocError(f"database image {name!r} has no descriptors in features.h5")
            descriptors = desc[keypoint_index]
        views.append(
            DatabaseView(
                name=name,
                point_index=point_index,
                bearings=points_cam[:, :2] / points_cam[:, 2:],
                colors=scene_map.rgb[point_index],
                descriptors=descriptors,
            )
        )
    return views


def match_query(
    matcher: Matcher,
    query: QueryView,
    scene_map: SceneMap,
    db_names: Sequence[str],
    db_features: Mapping[str, Features] | None,
) -> QueryMatches:
    matches = matcher.match(query, database_views(scene_map, db_names, db_features))
    return QueryMatches(
        keypoint_index=matches.keypoint_index,
        point3D_id=scene_map.point_ids[matches.point_index],
        scores=matches.scores,
        matcher=matcher.name,
        db_images=list(db_names),
    )


def main(
    feature_path: Path,
    map_path: Path | SceneMap,
    retrieval: Mapping[str, Sequence[str]],
    queries: Mapping[str, Camera],
    matches_path: Path,
    matcher: Matcher | str = "sift-nn",
    topk: int = 10,
    progress: bool = True,
) -> Path:
    """Match every query in ``queries`` against its top-``topk`` retrieved db images."""
    matcher = matchers.create(matcher) if isinstance(matcher, str) else matcher
    scene_map = map_path if isinstance(map_path, SceneMap) else SceneMap.load(map_path)
    known = set(scene_map.image_names)
    topk_lists = {}
    for q in queries:
        if q not in retrieval:
            raise DgclocError(f"query {q!r} has no retrieval pairs")
        topk_lists[q] = [d for d in retrieval[q] if d in known][:topk]
    db_needed = sorted({d for dbs in topk_lists.values() for d in dbs})
    db_features = (
        read_features_many(feature_path, db_needed) if matcher.needs_descriptors else None
    )
    with atomic_path(matches_path) as tmp, open_h5(tmp, "w") as fd:
        for name in track(list(queries), description="match", disable=not progress):
            features = read_features(feature_path, name)
            if matcher.needs_descriptors and features.descriptors is None:
                raise DgclocError(f"query {name!r} has no descriptors", feature_path)
            q = query_view(name, features, queries[name])
            write_query_matches(
                fd, name, match_query(matcher, q, scene_map, topk_lists[name], db_features)
            )
    return matches_path


def points_by_id(scene_map: SceneMap, point3D_ids: np.ndarray) -> np.ndarray:
    """World xyz of COLMAP point ids (ids in a map are sorted)."""
    index = np.searchsorted(scene_map.point_ids, point3D_ids)
    index = np.clip(index, 0, max(scene_map.num_points - 1, 0))
    if len(point3D_ids) and not np.all(scene_map.point_ids[index] == point3D_ids):
        raise DgclocError("matches refer to 3D points that are not in the map")
    return scene_map.xyz[index]
