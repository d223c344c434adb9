"""Stage 4 — match: 2D-3D matches of each query against the points of its retrieved db images."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
from rich.progress import track

from . import matchers
from .errors import DgclocError
from .geometry import Camera
from .io.atomic import atomic_path, check_output
from .io.features import (
    Features,
    check_image_size,
    open_h5,
    read_features,
    read_features_many,
)
from .io.matches import QueryMatches, write_query_matches
from .layout import TOPK
from .log import logger, plural
from .matchers.base import DatabaseView, Matcher, QueryView, describe_matcher
from .options import COUNT, check_number
from .provenance import Provenance, fingerprint, write_h5
from .scene_map import SceneMap, load_inputs


def query_view(name: str, features: Features, camera: Camera) -> QueryView:
    return QueryView(
        name=name,
        keypoints=features.keypoints,
        bearings=camera.bearings(features.keypoints),
        colors=features.colors,
        descriptors=features.descriptors,
        image_size=features.image_size,
        scores=features.scores,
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
        descriptors = keypoints = image_size = None
        if db_features is not None:
            desc = db_features[name].descriptors
            if desc is None:
                raise DgclocError(f"database image {name!r} has no descriptors in features.h5")
            descriptors = desc[keypoint_index]
            keypoints = db_features[name].keypoints[keypoint_index]
            image_size = db_features[name].image_size
        views.append(
            DatabaseView(
                name=name,
                point_index=point_index,
                bearings=points_cam[:, :2] / points_cam[:, 2:],
                colors=scene_map.rgb[point_index],
                descriptors=descriptors,
                keypoints=keypoints,
                image_size=image_size,
            )
        )
    return views


def match_query(
    matcher: Matcher,
    name: str,
    features: Features,
    camera: Camera,
    scene_map: SceneMap,
    db_names: Sequence[str],
    db_features: Mapping[str, Features] | None,
) -> QueryMatches:
    """One query against the points of its db images in ``scene_map``: the unit the stage
    repeats, and the demo's leave-one-out loop (each query against a map without it)."""
    query = query_view(name, features, camera)
    matches = matcher.match(query, database_views(scene_map, db_names, db_features))
    return QueryMatches(
        keypoint_index=matches.keypoint_index,
        point3D_id=scene_map.point_ids[matches.point_index],
        scores=matches.scores,
        matcher=matcher.name,
        db_images=list(db_names),
    )


def topk_lists(
    retrieval: Mapping[str, Sequence[str]],
    queries: Iterable[str],
    scene_map: SceneMap,
    topk: int,
    source: str = "the pairs",
) -> dict[str, list[str]]:
    """Each query's first ``topk`` distinct retrieved db images that the map holds.

    Pair entries naming images outside the map are skipped with one warning (a pair file of
    another scene, or images held out of the map); a query without pairs is an error.
    """
    check_number("--topk", topk, COUNT)
    known = set(scene_map.image_names)
    lists, unknown = {}, []
    for q in queries:
        if q not in retrieval:
            raise DgclocError(f"query {q!r} has no retrieval pairs in {source}")
        ranked = list(dict.fromkeys(retrieval[q]))
        unknown += [d for d in ranked if d not in known]
        lists[q] = [d for d in ranked if d in known][:topk]
    if unknown:
        n = len(set(unknown))
        logger.warning(f"{source} name{'s' if n > 1 else ''} {n} db image"
                       f"{'s' if n > 1 else ''} that the map does not hold (e.g. "
                       f"{unknown[0]!r}); skipped")
    return lists


def provenance(
    features: Provenance,
    scene_map: SceneMap,
    lists: Mapping[str, Sequence[str]],
    matcher: Matcher,
    topk: int,
    queries: Mapping[str, Camera],
) -> Provenance:
    """What a matches file is made from: features, map, pairs, matcher and query cameras (and
    the queries adapted weights were trained on, which then verify with the strict rule)."""
    settings = {"pairs": fingerprint(pairs={q: list(d) for q, d in lists.items()}),
                "matcher": describe_matcher(matcher), "topk": topk,
                "queries": {n: c.to_tokens() for n, c in queries.items()}}
    seen = queries_seen_in_adaptation(matcher, queries)
    if seen:  # only then: the fingerprints of every other run stay as they were
        settings["adapted_on_queries"] = seen
    return Provenance.create(
        "match", settings,
        {"features": features.fingerprint, "map": scene_map.provenance.fingerprint},
    )


def queries_seen_in_adaptation(matcher: Matcher, queries: Mapping[str, Camera]) -> list[str]:
    """The queries among the images the matcher's weights were adapted on (none for weights
    that were not adapted)."""
    return sorted(set(queries) & set((getattr(matcher, "adaptation", None) or {})
                                     .get("images", ())))


def adapted_rule_applies(matcher: Matcher, queries: Mapping[str, Camera]) -> bool:
    """Whether these queries' poses verify with the adapted weights' looser rule: weights
    adapted to the map that never trained on one of the queries. Weights that saw a query
    verify with the matcher's own, strict rule."""
    return "adapted_to_map" in matcher.describe() and not queries_seen_in_adaptation(matcher,
                                                                                      queries)


def warn_if_adapted_on_queries(matcher: Matcher, queries: Mapping[str, Camera]) -> None:
    """Weights adapted on a map that held some of the queries have seen those images: their
    poses say nothing of how the adapted weights localize new photos."""
    seen = queries_seen_in_adaptation(matcher, queries)
    if seen:
        logger.warning(f"the weights were adapted on a map that holds "
                       f"{plural(len(seen), 'query', 'queries')} (e.g. {seen[0]}): their poses do "
                       "not test the adapted weights on new photos, and they verify with the "
                       "strict rule of unadapted weights; adapt with --holdout")


def main(
    feature_path: Path,
    map_path: Path | SceneMap,
    retrieval: Mapping[str, Sequence[str]],
    queries: Mapping[str, Camera],
    matches_path: Path,
    matcher: Matcher | str = "sift-nn",
    topk: int = TOPK,
    progress: bool = True,
    pairs_source: str = "the pairs",
) -> Path:
    """Match every query in ``queries`` against its top-``topk`` retrieved db images."""
    check_output(matches_path, [feature_path, None if isinstance(map_path, SceneMap) else map_path])
    matcher = matchers.create(matcher) if isinstance(matcher, str) else matcher
    warn_if_adapted_on_queries(matcher, queries)
    features_prov, scene_map = load_inputs(feature_path, map_path)
    check_detector(matcher, features_prov.settings, feature_path)
    lists = topk_lists(retrieval, queries, scene_map, topk, pairs_source)
    db_features = database_features(feature_path, lists, matcher)

    def matched() -> Iterator[tuple[str, QueryMatches]]:
        """Each query matched as the file is written: never all of them held in memory."""
        for name in track(list(queries), description=f"match ({matcher.name})",
                          disable=not progress):
            features = query_features(feature_path, name, queries[name], matcher)
            yield name, match_query(matcher, name, features, queries[name], scene_map,
                                    lists[name], db_features)

    prov = provenance(features_prov, scene_map, lists, matcher, topk, queries)
    return write_matches(matches_path, prov, matched())


def database_features(feature_path: Path, lists: Mapping[str, Sequence[str]],
                      matcher: Matcher) -> dict[str, Features] | None:
    """The features of every db image in ``lists``, for a matcher that needs their
    descriptors; None for the others (they see the map's points only)."""
    if not matcher.needs_descriptors:
        return None
    return read_features_many(feature_path, sorted({d for dbs in lists.values() for d in dbs}))


def query_features(feature_path: Path, name: str, camera: Camera, matcher: Matcher,
                   with_descriptors: bool = True) -> Features:
    """A query's features, refused unless extracted at its camera's size and, for a matcher
    that needs them, with descriptors."""
    features = read_features(feature_path, name, with_descriptors)
    check_image_size(name, camera, features, feature_path)
    if matcher.needs_descriptors and features.descriptors is None:
        raise DgclocError(f"query {name!r} has no descriptors", feature_path)
    return features


def write_matches(matches_path: Path, prov: Provenance,
                  matches: Mapping[str, QueryMatches] | Iterable[tuple[str, QueryMatches]]
                  ) -> Path:
    """The matches file: ``prov``, then each query's matches in the order given. The stage and
    a distributed run (:mod:`dgcloc.distributed`) both write it here, so in the same order
    they write the same bytes."""
    with atomic_path(matches_path) as tmp, open_h5(tmp, "w") as fd:
        write_h5(fd, prov)
        for name, m in (matches.items() if isinstance(matches, Mapping) else matches):
            write_query_matches(fd, name, m)
    return matches_path


def check_detector(matcher: Matcher, features_settings: dict, feature_path: Path) -> None:
    """Refuse a descriptor matcher on another detector's descriptors (RootSIFT of XFeat's, or
    the reverse, would match garbage without an error)."""
    from .features import detector_of

    wanted = getattr(matcher, "detector", None)
    found = detector_of(features_settings)
    if wanted is not None and wanted != found:
        raise DgclocError(f"--matcher {matcher.name} matches {wanted} descriptors, but these "
                          f"features are {found} (extract with --detector {wanted}, or choose "
                          "a matcher for them)", feature_path)
    trained = getattr(matcher, "trained_detector", None)
    if trained is not None and found not in trained.split("+"):
        logger.warning(f"{matcher.name}: these weights were trained on {trained} keypoints, the "
                       f"features are {found}: a zero-shot transfer (docs/model_card.md)")


def point_index_by_id(scene_map: SceneMap, point3D_ids: np.ndarray) -> np.ndarray:
    """Map point indices of COLMAP point ids (ids in a map are sorted)."""
    index = np.searchsorted(scene_map.point_ids, point3D_ids)
    index = np.clip(index, 0, max(scene_map.num_points - 1, 0))
    if len(point3D_ids) and not np.all(scene_map.point_ids[index] == point3D_ids):
        raise DgclocError("matches refer to 3D points that are not in the map")
    return index.astype(np.int64)


def points_by_id(scene_map: SceneMap, point3D_ids: np.ndarray) -> np.ndarray:
    """World xyz of COLMAP point ids."""
    return scene_map.xyz[point_index_by_id(scene_map, point3D_ids)]
