"""A whole localization run on a generic scene: every stage, reusing finished ones.

Inputs: an image folder, a COLMAP model of the database images, queries (a list with
intrinsics, or images held out of the model), optionally a pair file and ground truth.
Outputs in the work directory (hloc names where hloc has one)::

    features.h5  map.h5  pairs-query.txt  matches-<matcher>.h5
    poses.txt  poses_log.json  report.json  [report.md  error_curves.png]

A stage is reused when its output records (:mod:`dgcloc.provenance`) that it was made from
the same inputs and settings; otherwise it is recomputed. ``pairs-query.txt`` cannot hold
its provenance, so ``stages.json`` keeps it, with the file's content digest.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track

from . import features as extract_stage
from . import match as match_stage
from . import matchers, scene_map
from .errors import DgclocError
from .evaluation import DEFAULT_THRESHOLDS, check_gt_coverage, evaluate_poses
from .geometry import Camera, Rigid3d
from .io.atomic import write_text_atomic
from .io.features import check_image_size, list_h5_names, read_features
from .io.matches import read_all_matches
from .io.text import read_pairs, read_poses, read_query_list, write_pairs, write_poses
from .localize import PnPConfig, PoseResult, estimate_pose
from .log import logger
from .options import COUNT, bounded, check_fields
from .pairs import retrieval_pairs
from .provenance import (
    Provenance,
    existing_fingerprint,
    file_digest,
    fingerprint,
    read_h5_file,
    require_input,
)
from .report import print_report, write_report
from .scene_map import SceneMap
from .verification import VerifyConfig, default_for, support_images
from .verification import verify as verify_pose

STAGES_FILE = "stages.json"


@dataclass
class RunConfig:
    matcher: str = "sift-nn"
    matcher_options: dict = field(default_factory=dict)
    topk: int = bounded(10, COUNT)
    max_keypoints: int = bounded(1024, COUNT)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    verify: VerifyConfig | None = None  # None: the matcher's rule (verification.DEFAULTS)
    units: str = "scene units"

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass
class RunOutputs:
    workdir: Path
    poses: Path
    log: Path
    report: Path
    results: list[PoseResult]
    timings: dict[str, float]


class _PairsBook:
    """Remembers how ``pairs-query.txt`` was made (a text file cannot hold its provenance):
    the fingerprint of the retrieval's inputs and the digest of the file's content, so an
    edited or replaced pair file is never taken for the retrieval's output."""

    def __init__(self, workdir: Path):
        self.path = workdir / STAGES_FILE
        try:
            self.book = json.loads(self.path.read_text()) if self.path.exists() else {}
        except (OSError, ValueError):
            self.book = {}

    def fresh(self, output: Path, fp: str) -> bool:
        entry = self.book.get(output.name)
        return (isinstance(entry, dict) and output.exists() and entry.get("fingerprint") == fp
                and entry.get("sha256") == file_digest(output))

    def record(self, output: Path, fp: str) -> None:
        self.book[output.name] = {"fingerprint": fp, "sha256": file_digest(output)}
        write_text_atomic(self.path, json.dumps(self.book, indent=2))


def holdout_queries(
    model_dir: Path, names: Sequence[str]
) -> tuple[dict[str, Camera], dict[str, Rigid3d]]:
    """Cameras and model poses of images held out of a model, as queries + ground truth."""
    rec = scene_map.read_model(model_dir)
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    cameras, poses = {}, {}
    for name in names:
        if name not in by_name:
            raise DgclocError(f"held-out image {name!r} is not registered in the model", model_dir)
        im = by_name[name]
        cameras[name] = Camera.from_pycolmap(rec.cameras[im.camera_id])
        poses[name] = Rigid3d.from_pycolmap(im.cam_from_world())
    return cameras, poses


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
    features_prov, smap = match_stage.load_inputs(feature_path, map_path)
    matches_prov = read_h5_file(matches_path, "match")
    verify = verify or default_for(matches_prov.settings.get("matcher", {}).get("name", ""))
    require_input(matches_prov, matches_path, "features", features_prov, Path(feature_path))
    where = map_path if not isinstance(map_path, SceneMap) else Path("map.h5")
    require_input(matches_prov, matches_path, "map", smap.provenance, where)
    matched_cameras = matches_prov.settings.get("queries", {})
    all_matches = read_all_matches(matches_path)
    results = []
    for name in track(list(queries), description="localize", disable=not progress):
        if name not in all_matches:
            raise DgclocError(f"query {name!r} is not in the matches file", matches_path)
        if matched_cameras.get(name) != queries[name].to_tokens():
            raise DgclocError(
                f"query {name!r} was matched with another camera ({matched_cameras.get(name)}) "
                "than the query list gives: use the query list of the match step",
                matches_path)
        m = all_matches[name]
        features = read_features(feature_path, name, with_descriptors=False)
        check_image_size(name, queries[name], features, feature_path)
        if len(m) and int(m.keypoint_index.max()) >= len(features):
            raise DgclocError(f"query {name!r}: matches refer to keypoints the features file "
                              "does not have", matches_path)
        points = match_stage.point_index_by_id(smap, m.point3D_id)
        result = localize_query(name, features.keypoints[m.keypoint_index], points, smap,
                                m.db_images, queries[name], features.image_size, conf, verify)
        results.append(result)
    inputs = {"features": features_prov.fingerprint, "map": smap.provenance.fingerprint,
              "matches": matches_prov.fingerprint}
    return results, inputs


def localize_query(
    name: str,
    keypoints: np.ndarray,
    points: np.ndarray,
    smap: SceneMap,
    db_images: Sequence[str],
    camera: Camera,
    image_size: tuple[int, int],
    conf: PnPConfig,
    verify: VerifyConfig,
) -> PoseResult:
    """PnP on one query's matches (keypoints ↔ map point indices), then verification.

    The verification is always recorded; the pose is refused only when ``verify.enabled``.
    """
    result = estimate_pose(name, keypoints, smap.xyz[points], camera, conf)
    if not result.success:
        return result
    db = smap.image_indices(db_images)
    inlier_points = np.unique(points[result.inlier_mask])
    support = support_images(inlier_points, smap.track_offsets, smap.track_image, db)
    rest = ~result.inlier_mask
    rival = estimate_pose(name, keypoints[rest], smap.xyz[points[rest]], camera,
                          replace(conf, local_optimization=False))
    result.verification = verify_pose(keypoints, result.inlier_mask, image_size, support,
                                      verify.grid, rival.num_inliers)
    return result.verified(verify)


def log_path_for(poses_path: Path) -> Path:
    """``poses.txt`` → ``poses_log.json``; ``poses-dgcgnn.txt`` → ``poses-dgcgnn_log.json``."""
    return poses_path.with_name(f"{poses_path.stem}_log.json")


def write_pose_outputs(poses_path: Path, results: Sequence[PoseResult], conf: PnPConfig,
                       cameras: Mapping[str, Camera], inputs: Mapping[str, str],
                       verify: VerifyConfig | None = None):
    """``poses.txt`` (hloc results) and its log, which records what the poses came from and
    the digest of the poses file, so a report never pairs a log with other poses."""
    poses_path = Path(poses_path)
    verify = verify or VerifyConfig()
    log_path = log_path_for(poses_path)
    write_poses(poses_path, {r.name: r.cam_from_world for r in results if r.success})
    records = [{**r.log_record(), "camera": asdict(cameras[r.name])} for r in results]
    prov = Provenance.create("localize", {"pnp": asdict(conf), "verify": asdict(verify)}, inputs)
    log = {"pnp": asdict(conf), "verify": asdict(verify), "provenance": asdict(prov),
           "poses_sha256": file_digest(poses_path), "queries": records}
    write_text_atomic(log_path, json.dumps(log, indent=2))
    return poses_path, log_path


@dataclass
class Scene:
    """What one run localizes: images, db images, queries, and how the map is built.

    ``map_settings`` is everything the map depends on besides the features (the model's
    content, the held-out images, ...): with the features' fingerprint it is the map's
    provenance, which decides whether an existing ``map.h5`` is reused.
    """

    images: Path
    db_names: list[str]
    queries: dict[str, Camera]
    build_map: Callable[[Path], SceneMap]  # features.h5 -> SceneMap (not yet saved)
    map_settings: dict
    gt: dict[str, Rigid3d] = field(default_factory=dict)
    pairs: dict[str, list[str]] | None = None
    thresholds: tuple = DEFAULT_THRESHOLDS
    notes: list[str] = field(default_factory=list)


def run(
    workdir: Path,
    images: Path,
    sfm: Path,
    queries: Path | None = None,
    holdout: Sequence[str] = (),
    pairs: Path | None = None,
    gt: Path | None = None,
    conf: RunConfig | None = None,
    title: str | None = None,
    progress: bool = True,
    console: Console | None = None,
) -> RunOutputs:
    """Run extract → map → pairs → match → localize (→ report) on a generic scene."""
    console = console or Console()
    holdout = list(holdout)
    gt_poses: dict[str, Rigid3d] = {}
    if holdout and queries is not None:
        raise DgclocError("give either --queries or --holdout, not both")
    if holdout:
        query_cams, gt_poses = holdout_queries(sfm, holdout)
    elif queries is not None:
        query_cams = read_query_list(queries)
    else:
        raise DgclocError("give --queries LIST or --holdout NAME")
    if gt is not None:
        gt_poses = read_poses(gt)
        check_gt_coverage(query_cams, gt_poses, gt)
    retrieval = None
    if pairs is not None:
        retrieval = read_pairs(pairs)
        missing = [q for q in query_cams if q not in retrieval]
        if missing:
            raise DgclocError(f"no pairs for query {missing[0]!r}", pairs)
    db_names = sorted(im.name for im in scene_map.read_model(sfm).images.values() if im.has_pose)
    db_names = [n for n in db_names if n not in set(holdout)]
    in_model = sorted(set(query_cams) & set(db_names))
    if in_model:
        logger.warning(
            f"{plural(len(in_model), 'query is a database image', 'queries are database images')}"
            f" of the model (e.g. {in_model[0]}), so the map still holds their own points; use "
            "--holdout to localize model images honestly")

    def build(feature_path: Path) -> SceneMap:
        smap = scene_map.build_map(scene_map.read_model(sfm), feature_path, holdout, progress)
        scene_map.check_not_empty(smap, sfm, holdout)
        return smap

    scene = Scene(
        images=Path(images), db_names=db_names, queries=query_cams, build_map=build,
        map_settings=scene_map.map_settings(sfm, holdout), gt=gt_poses, pairs=retrieval,
    )
    return run_scene(scene, workdir, conf, title, progress, console)


def plural(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def run_scene(
    scene: Scene,
    workdir: Path,
    conf: RunConfig | None = None,
    title: str | None = None,
    progress: bool = True,
    console: Console | None = None,
) -> RunOutputs:
    """Every stage of one run in ``workdir``, reusing a stage file only when its recorded
    provenance is exactly what this run would make (not merely when it exists)."""
    conf = conf or RunConfig()
    console = console or Console()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    query_cams = scene.queries

    t = time.perf_counter()
    feature_path = workdir / "features.h5"
    extract_conf = extract_stage.with_max_keypoints(
        extract_stage.confs["sift"], conf.max_keypoints
    )
    features_prov = extract_stage.provenance(scene.images, extract_conf)
    fresh = existing_fingerprint(feature_path, "extract") == features_prov.fingerprint
    wanted = sorted(set(scene.db_names) | set(query_cams))
    if not fresh or set(wanted) - set(list_h5_names(feature_path)):
        extract_stage.main(scene.images, feature_path, wanted, extract_conf,
                           overwrite=not fresh, progress=progress)
    timings["extract"] = time.perf_counter() - t

    t = time.perf_counter()
    map_path = workdir / "map.h5"
    map_prov = Provenance.create("map", scene.map_settings,
                                 {"features": features_prov.fingerprint})
    if existing_fingerprint(map_path, "map") == map_prov.fingerprint:
        smap = SceneMap.load(map_path)
    else:
        smap = scene.build_map(feature_path)
        smap.provenance = map_prov
        smap.save(map_path)
    timings["map"] = time.perf_counter() - t

    t = time.perf_counter()
    pairs_path = workdir / "pairs-query.txt"
    book = _PairsBook(workdir)
    if scene.pairs is not None:
        retrieval = {q: scene.pairs[q] for q in query_cams}
        write_pairs(pairs_path, retrieval)
        book.record(pairs_path, fingerprint(given=retrieval))
    else:
        fp_pairs = fingerprint(map=map_prov.fingerprint, queries=sorted(query_cams),
                               topk=conf.topk)
        if not book.fresh(pairs_path, fp_pairs):
            retrieval = retrieval_pairs(feature_path, list(query_cams), smap.image_names,
                                        conf.topk)
            write_pairs(pairs_path, retrieval)
            book.record(pairs_path, fp_pairs)
        retrieval = read_pairs(pairs_path)
    timings["pairs"] = time.perf_counter() - t

    t = time.perf_counter()
    matches_path = workdir / f"matches-{conf.matcher}.h5"
    matcher = matchers.create(conf.matcher, **conf.matcher_options)
    lists = match_stage.topk_lists(retrieval, query_cams, smap, conf.topk, str(pairs_path))
    expected = match_stage.provenance(features_prov, smap, lists, matcher, conf.topk,
                                      query_cams)
    if existing_fingerprint(matches_path, "match") != expected.fingerprint:
        match_stage.main(feature_path, smap, lists, query_cams, matches_path, matcher,
                         conf.topk, progress)
    timings["match"] = time.perf_counter() - t

    t = time.perf_counter()
    verify = conf.verify or default_for(conf.matcher)
    results, inputs = localize_all(feature_path, smap, matches_path, query_cams, conf.pnp,
                                   progress, verify)
    poses_path, log_path = write_pose_outputs(workdir / "poses.txt", results, conf.pnp,
                                              query_cams, inputs, verify)
    timings["localize"] = time.perf_counter() - t

    title = title or f"dgcloc localize ({conf.matcher}, top-{conf.topk})"
    extra = run_facts(smap, map_path, results, conf)
    extra["images"] = str(scene.images.resolve())
    extra["provenance"] = inputs
    report_path = workdir / "report.json"
    if scene.gt:
        evaluation = evaluate_poses(
            {r.name: r.cam_from_world for r in results}, scene.gt, list(query_cams),
            scene.thresholds,
        )
        write_report(evaluation, workdir, title=title, units=conf.units, timings=timings,
                     extra=extra, notes=scene.notes)
        print_report(evaluation, title=title, units=conf.units, console=console, timings=timings,
                     notes=scene.notes)
    else:
        record = {"title": title, "units": conf.units, "evaluation": None,
                  "timings": timings, "extra": extra, "notes": list(scene.notes)}
        write_text_atomic(report_path, json.dumps(record, indent=2))
    return RunOutputs(workdir, poses_path, log_path, report_path, results, timings)


def scene_from_dataset(inputs) -> Scene:
    """A :class:`Scene` from :func:`dgcloc.datasets.prepare_scene`'s inputs."""
    settings = {"dataset": inputs.dataset, "scene": inputs.scene, "route": inputs.route,
                "images": Path(inputs.images).resolve().as_posix(),
                "db_images": fingerprint(names=sorted(inputs.db_names)),
                "map_version": scene_map.MAP_VERSION}
    if inputs.sfm is not None:
        settings["model"] = scene_map.model_digest(inputs.sfm)
    notes = [*([inputs.protocol.notes] if inputs.protocol.notes else []), *inputs.notes]
    return Scene(
        images=Path(inputs.images), db_names=list(inputs.db_names), queries=inputs.queries,
        build_map=inputs.build_map, map_settings=settings, gt=inputs.gt, pairs=inputs.pairs,
        thresholds=tuple(inputs.protocol.thresholds),
        notes=[f"protocol: {inputs.protocol.name}", *notes],
    )


def run_facts(smap: SceneMap, map_path: Path | None, results, conf: RunConfig) -> dict:
    info = smap.info(map_path if map_path is not None and map_path.exists() else None)
    return {
        "matcher": conf.matcher,
        "topk": conf.topk,
        "pnp": asdict(conf.pnp),
        "n_queries": len(results),
        "n_localized": sum(r.success for r in results),
        "mean_matches": sum(r.num_matches for r in results) / max(len(results), 1),
        "mean_inliers": sum(r.num_inliers for r in results) / max(len(results), 1),
        "map": info,
    }
