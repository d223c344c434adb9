"""Stage 5 — localize: the pose of every query from its matches, as hloc's ``localize_sfm``.

Reads a run's features, map and matches (and the query cameras: a query list, or by default
the cameras the match stage recorded), estimates each query's pose (:mod:`dgcloc.pnp`),
verifies it (:mod:`dgcloc.verification`) and writes ``poses.txt`` (hloc's results format)
with its log ``poses_log.json``. The inputs are checked against each other first, from the
provenance each file records: matches of other features, of another map or of other query
cameras would give confident poses from mismatched data.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track

from .errors import DgclocError
from .evaluation import Evaluation, check_gt_coverage, evaluate_poses
from .features import detector_of
from .geometry import Camera
from .guided import GuidedConfig, guided_pass
from .io.atomic import check_output, write_text_atomic
from .io.features import Features, check_image_size, read_features
from .io.matches import QueryMatches, read_all_matches
from .io.text import read_poses, read_query_list, write_poses
from .layout import MAP, log_for
from .match import point_index_by_id
from .pnp import PnPConfig, PoseResult, confs, estimate_pose, localized
from .provenance import Provenance, file_digest, read_h5_file, require_input
from .scene_map import SceneMap, load_inputs
from .verification import VerifyConfig, default_for, solver_apart, support_images
from .verification import verify as verify_pose


@dataclass(frozen=True)
class LocalizeOutputs:
    poses: Path
    log: Path
    results: list[PoseResult]
    evaluation: Evaluation | None = None  # with ground truth; the report stage writes it


def recorded_queries(matches_path: Path) -> dict[str, Camera]:
    """The query cameras a matches file was made with (the match stage records them), so
    the poses of a finished match step need no query list."""
    prov = read_h5_file(matches_path, "match")
    try:
        return {name: Camera.from_tokens(tokens)
                for name, tokens in prov.settings["queries"].items()}
    except (KeyError, AttributeError, TypeError, ValueError):
        raise DgclocError("records no query cameras: give --queries", matches_path) from None


def recorded_rule(matches_prov: Provenance, features_prov: Provenance) -> VerifyConfig:
    """The default verification rule of what a matches file records: its matcher, whether its
    weights were adapted to the map, and the keypoints of the features it was made from. Stage
    mode verifies with it whatever matcher the command line names."""
    matcher = matches_prov.settings.get("matcher", {})
    if not isinstance(matcher, dict):
        matcher = {}
    adapted = "adapted_to_map" in matcher and not matches_prov.settings.get("adapted_on_queries")
    return default_for(str(matcher.get("name", "")), adapted, detector_of(features_prov.settings))


# The independent estimate each pose is checked against (verification.solver_apart).
OTHER_SOLVER = {"opencv": "pycolmap", "pycolmap": "opencv"}


def localize_query(
    name: str,
    matches: QueryMatches,
    features: Features,
    camera: Camera,
    scene_map: SceneMap,
    conf: PnPConfig,
    verify: VerifyConfig,
    guided: GuidedConfig | None = None,
) -> PoseResult:
    """PnP on one query's matches against ``scene_map``, then verification: the unit every
    run repeats, and the demo's leave-one-out loop (each query against a map without it).

    With ``guided``, the first pose is re-estimated from pairs found near its projections
    (:mod:`dgcloc.guided`), and verified on those; a pose the pass cannot confirm is a
    failure. The verification is always recorded; the pose is refused only when
    ``verify.enabled``.
    """
    points = point_index_by_id(scene_map, matches.point3D_id)
    keypoints = features.keypoints[matches.keypoint_index]
    result = estimate_pose(name, keypoints, scene_map.xyz[points], camera, conf)
    if not result.success:
        return result
    db = scene_map.image_indices(matches.db_images)
    if guided is not None:
        start = time.perf_counter()
        second = guided_pass(name, features.keypoints, features.colors, camera, scene_map, db,
                             result.cam_from_world, conf, guided)
        # the time of both passes, as a user waits for them
        spent = replace(second.pose, time_s=result.time_s + time.perf_counter() - start)
        if not spent.success:
            return spent
        result, points = spent, second.matches.point_index
        keypoints = features.keypoints[second.matches.keypoint_index]
    inlier_points = np.unique(points[result.inlier_mask])
    support = support_images(inlier_points, scene_map.track_offsets, scene_map.track_image, db)
    rest = ~result.inlier_mask
    rival = estimate_pose(name, keypoints[rest], scene_map.xyz[points[rest]], camera,
                          replace(conf, local_optimization=False))
    other = estimate_pose(name, keypoints, scene_map.xyz[points], camera,
                          replace(conf, solver=OTHER_SOLVER[conf.solver]))
    apart = solver_apart(result.cam_from_world, other.cam_from_world if other.success else None,
                         scene_map.xyz[points[result.inlier_mask]])
    result.verification = verify_pose(keypoints, result.inlier_mask, features.image_size,
                                      support, verify.grid, rival.num_inliers, apart)
    return result.verified(verify)


def localize_all(
    feature_path: Path,
    map_path: Path | SceneMap,
    matches_path: Path,
    queries: Mapping[str, Camera],
    conf: PnPConfig,
    progress: bool = True,
    verify: VerifyConfig | None = None,
) -> tuple[list[PoseResult], dict[str, str]]:
    """PnP and verification for every query; also returns the fingerprints of the stage
    files it used. A pose that fails ``verify`` is a failure with its reasons (and kept in the
    result as ``rejected_pose``); ``verify.enabled=False`` accepts every estimated pose.

    The matches file must have been made from these features and this map, and with the
    same query cameras: anything else would give confident poses from mismatched data.
    """
    features_prov, smap = load_inputs(feature_path, map_path)
    matches_prov, all_matches = read_matches_of(matches_path, feature_path, features_prov,
                                                map_path, smap)
    verify = verify or recorded_rule(matches_prov, features_prov)
    matched_cameras = matches_prov.settings.get("queries", {})
    results = []
    for name in track(list(queries), description="localize", disable=not progress):
        m, features = query_inputs(name, queries[name], all_matches, matched_cameras,
                                   feature_path, matches_path)
        results.append(localize_query(name, m, features, queries[name], smap, conf, verify))
    inputs = {"features": features_prov.fingerprint, "map": smap.provenance.fingerprint,
              "matches": matches_prov.fingerprint}
    return results, inputs


def read_matches_of(matches_path: Path, feature_path: Path, features_prov: Provenance,
                    map_path: Path | SceneMap, smap: SceneMap,
                    ) -> tuple[Provenance, dict[str, QueryMatches]]:
    """A matches file's provenance and matches, refused unless it was made from these
    features and this map."""
    matches_prov = read_h5_file(matches_path, "match")
    require_input(matches_prov, matches_path, "features", features_prov, Path(feature_path))
    where = map_path if not isinstance(map_path, SceneMap) else Path(MAP)
    require_input(matches_prov, matches_path, "map", smap.provenance, where)
    return matches_prov, read_all_matches(matches_path)


def query_inputs(
    name: str,
    camera: Camera,
    all_matches: Mapping[str, QueryMatches],
    matched_cameras: Mapping[str, list[str]] | None,
    feature_path: Path,
    matches_path: Path | None,
) -> tuple[QueryMatches, Features]:
    """A query's matches and features (without descriptors), refused unless the matches were
    made with this camera (``matched_cameras``, as the matches file records them; None: not
    recorded) and refer to keypoints the features file has."""
    if name not in all_matches:
        raise DgclocError(f"query {name!r} is not in the matches file", matches_path)
    if matched_cameras is not None and matched_cameras.get(name) != camera.to_tokens():
        raise DgclocError(
            f"query {name!r} was matched with another camera ({matched_cameras.get(name)}) "
            "than the query list gives: use the query list of the match step",
            matches_path)
    m = all_matches[name]
    features = read_features(feature_path, name, with_descriptors=False)
    check_image_size(name, camera, features, feature_path)
    if len(m) and int(m.keypoint_index.max()) >= len(features):
        raise DgclocError(f"query {name!r}: matches refer to keypoints the features file "
                          "does not have", matches_path)
    return m, features


def write_pose_outputs(poses_path: Path, results: Sequence[PoseResult], conf: PnPConfig,
                       cameras: Mapping[str, Camera], inputs: Mapping[str, str],
                       verify: VerifyConfig | None = None) -> tuple[Path, Path]:
    """``poses.txt`` (hloc results) and its log, which records what the poses came from and
    the digest of the poses file, so a report never pairs a log with other poses."""
    poses_path = Path(poses_path)
    verify = verify or VerifyConfig()
    log_path = log_for(poses_path)
    write_poses(poses_path, {r.name: r.cam_from_world for r in results if r.success})
    records = [{**r.log_record(), "camera": asdict(cameras[r.name])} for r in results]
    prov = Provenance.create("localize", {"pnp": asdict(conf), "verify": asdict(verify)}, inputs)
    log = {"pnp": asdict(conf), "verify": asdict(verify), "provenance": asdict(prov),
           "poses_sha256": file_digest(poses_path), "queries": records}
    write_text_atomic(log_path, json.dumps(log, indent=2))
    return poses_path, log_path


def main(
    feature_path: Path,
    map_path: Path,
    matches_path: Path,
    poses_path: Path,
    queries: Path | Mapping[str, Camera] | None = None,
    conf: PnPConfig | str = "default",
    verify: VerifyConfig | None = None,
    gt: Path | None = None,
    progress: bool = True,
    console: Console | None = None,
) -> LocalizeOutputs:
    """Localize the queries of a matches file and write ``poses_path`` and its log.

    ``queries`` is a query list (or its cameras); by default the cameras the matches file
    records. ``conf`` is a :class:`PnPConfig` or a preset name (:data:`dgcloc.pnp.confs`);
    ``verify`` defaults to the matcher's rule. With ``gt`` (checked to cover every query
    before anything runs) the poses are also evaluated (``LocalizeOutputs.evaluation``), for
    the report stage to write.
    """
    console = console or Console()
    inputs = [feature_path, map_path, matches_path, queries if isinstance(queries, Path) else None,
              gt]
    for output in (poses_path, log_for(Path(poses_path))):
        check_output(output, inputs)
    conf = confs[conf] if isinstance(conf, str) else conf
    if queries is None:
        cameras = recorded_queries(matches_path)
    elif isinstance(queries, Mapping):
        cameras = dict(queries)
    else:
        cameras = read_query_list(queries)
    gt_poses = None
    if gt is not None:
        gt_poses = read_poses(gt)
        check_gt_coverage(cameras, gt_poses, gt)
    results, inputs = localize_all(feature_path, map_path, matches_path, cameras, conf,
                                   progress, verify)
    poses, log = write_pose_outputs(poses_path, results, conf, cameras, inputs, verify)
    console.print(f"{localized(results)} → {poses} (log {log})")
    if gt_poses is None:
        return LocalizeOutputs(poses, log, results)
    evaluation = evaluate_poses({r.name: r.cam_from_world for r in results}, gt_poses,
                                list(cameras), gt_path=gt)
    return LocalizeOutputs(poses, log, results, evaluation)
