"""A whole localization run on a generic scene: every stage, reusing finished ones.

Inputs: an image folder, a COLMAP model of the database images, queries (a list with
intrinsics, or images held out of the model), optionally a pair file and ground truth.
Outputs in the work directory (hloc names where hloc has one)::

    features.h5  map.h5  pairs-query.txt  matches-<matcher>.h5
    poses.txt  poses_log.json  report.json  [report.md  error_curves.png]

A stage is reused when its output exists and was produced from the same inputs and
settings (recorded in ``stages.json``); otherwise it is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rich.console import Console
from rich.progress import track

from . import __version__, matchers, scene_map
from . import features as extract_stage
from . import match as match_stage
from .errors import DgclocError
from .evaluation import DEFAULT_THRESHOLDS, evaluate_poses
from .geometry import Camera, Rigid3d
from .io.atomic import write_text_atomic
from .io.features import list_h5_names, read_features
from .io.matches import read_all_matches
from .io.text import read_pairs, read_poses, read_query_list, write_pairs, write_poses
from .localize import PnPConfig, PoseResult, estimate_pose
from .pairs import retrieval_pairs
from .report import print_report, write_report
from .scene_map import SceneMap

STAGES_FILE = "stages.json"


@dataclass
class RunConfig:
    matcher: str = "sift-nn"
    matcher_options: dict = field(default_factory=dict)
    topk: int = 10
    max_keypoints: int = 1024
    pnp: PnPConfig = field(default_factory=PnPConfig)
    units: str = "scene units"


@dataclass
class RunOutputs:
    workdir: Path
    poses: Path
    log: Path
    report: Path
    results: list[PoseResult]
    timings: dict[str, float]


def _fingerprint(**values) -> str:
    blob = json.dumps({"dgcloc": __version__, **values}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class _StageBook:
    """Remembers which inputs and settings produced each output of a work directory."""

    def __init__(self, workdir: Path):
        self.path = workdir / STAGES_FILE
        self.book = json.loads(self.path.read_text()) if self.path.exists() else {}

    def fresh(self, output: Path, fingerprint: str) -> bool:
        return output.exists() and self.book.get(output.name) == fingerprint

    def record(self, output: Path, fingerprint: str) -> None:
        self.book[output.name] = fingerprint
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
    smap: SceneMap,
    matches_path: Path,
    queries: Mapping[str, Camera],
    conf: PnPConfig,
    progress: bool = True,
) -> list[PoseResult]:
    all_matches = read_all_matches(matches_path)
    results = []
    for name in track(list(queries), description="localize", disable=not progress):
        if name not in all_matches:
            raise DgclocError(f"query {name!r} is not in the matches file", matches_path)
        m = all_matches[name]
        keypoints = read_features(feature_path, name, with_descriptors=False).keypoints
        xyz = match_stage.points_by_id(smap, m.point3D_id)
        results.append(estimate_pose(name, keypoints[m.keypoint_index], xyz, queries[name], conf))
    return results


def write_pose_outputs(workdir: Path, results: Sequence[PoseResult], conf: PnPConfig,
                       cameras: Mapping[str, Camera]):
    poses_path, log_path = workdir / "poses.txt", workdir / "poses_log.json"
    write_poses(poses_path, {r.name: r.cam_from_world for r in results if r.success})
    records = [{**r.log_record(), "camera": asdict(cameras[r.name])} for r in results]
    log = {"pnp": asdict(conf), "queries": records}
    write_text_atomic(log_path, json.dumps(log, indent=2))
    return poses_path, log_path


@dataclass
class Scene:
    """What one run localizes: images, db images, queries, and how the map is built."""

    images: Path
    db_names: list[str]
    queries: dict[str, Camera]
    build_map: Callable[[Path, Path], SceneMap]  # (features.h5, map.h5) -> saved SceneMap
    map_fingerprint: str
    gt: dict[str, Rigid3d] = field(default_factory=dict)
    pairs: dict[str, list[str]] | None = None
    thresholds: tuple = DEFAULT_THRESHOLDS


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
    if holdout:
        query_cams, gt_poses = holdout_queries(sfm, holdout)
    elif queries is not None:
        query_cams = read_query_list(queries)
    else:
        raise DgclocError("give --queries LIST or --holdout NAME")
    if gt is not None:
        gt_poses = read_poses(gt)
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
        console.print(
            f"[yellow]warning:[/] {len(in_model)} queries (e.g. {in_model[0]}) are database "
            "images of the model, so the map still holds their own points; use --holdout "
            "to localize model images honestly"
        )

    def build(feature_path: Path, map_path: Path) -> SceneMap:
        return scene_map.main(sfm, feature_path, map_path, exclude=holdout, progress=progress)

    scene = Scene(
        images=Path(images), db_names=db_names, queries=query_cams, build_map=build,
        map_fingerprint=_fingerprint(sfm=str(Path(sfm).resolve()), exclude=sorted(holdout)),
        gt=gt_poses, pairs=retrieval,
    )
    return run_scene(scene, workdir, conf, title, progress, console)


def run_scene(
    scene: Scene,
    workdir: Path,
    conf: RunConfig | None = None,
    title: str | None = None,
    progress: bool = True,
    console: Console | None = None,
) -> RunOutputs:
    """Every stage of one run in ``workdir``, reusing outputs made from the same inputs."""
    conf = conf or RunConfig()
    console = console or Console()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    book = _StageBook(workdir)
    timings: dict[str, float] = {}
    query_cams = scene.queries

    t = time.perf_counter()
    feature_path = workdir / "features.h5"
    extract_conf = extract_stage.with_max_keypoints(
        extract_stage.confs["sift"], conf.max_keypoints
    )
    fp = _fingerprint(images=str(scene.images.resolve()), conf=asdict(extract_conf))
    if not book.fresh(feature_path, fp):
        feature_path.unlink(missing_ok=True)
    wanted = sorted(set(scene.db_names) | set(query_cams))
    if set(wanted) - set(list_h5_names(feature_path)):
        extract_stage.main(scene.images, feature_path, wanted, extract_conf, progress=progress)
    book.record(feature_path, fp)
    timings["extract"] = time.perf_counter() - t

    t = time.perf_counter()
    map_path = workdir / "map.h5"
    fp = _fingerprint(scene=scene.map_fingerprint, features=fp,
                      map_version=scene_map.MAP_VERSION)
    if book.fresh(map_path, fp):
        smap = SceneMap.load(map_path)
    else:
        smap = scene.build_map(feature_path, map_path)
        book.record(map_path, fp)
    timings["map"] = time.perf_counter() - t

    t = time.perf_counter()
    pairs_path = workdir / "pairs-query.txt"
    if scene.pairs is not None:
        retrieval = {q: scene.pairs[q] for q in query_cams}
        write_pairs(pairs_path, retrieval)
        book.record(pairs_path, _fingerprint(given=pairs_path.read_text()))
    else:
        fp_pairs = _fingerprint(map=fp, queries=sorted(query_cams), topk=conf.topk)
        if not book.fresh(pairs_path, fp_pairs):
            retrieval = retrieval_pairs(feature_path, list(query_cams), smap.image_names, conf.topk)
            write_pairs(pairs_path, retrieval)
            book.record(pairs_path, fp_pairs)
        retrieval = read_pairs(pairs_path)
    timings["pairs"] = time.perf_counter() - t

    t = time.perf_counter()
    matches_path = workdir / f"matches-{conf.matcher}.h5"
    fp = _fingerprint(
        map=fp, pairs=pairs_path.read_text(), matcher=conf.matcher,
        options=conf.matcher_options, topk=conf.topk,
        queries=sorted((n, asdict(c)) for n, c in query_cams.items()),
    )
    if not book.fresh(matches_path, fp):
        matcher = matchers.create(conf.matcher, **conf.matcher_options)
        match_stage.main(
            feature_path, smap, retrieval, query_cams, matches_path, matcher, conf.topk, progress
        )
        book.record(matches_path, fp)
    timings["match"] = time.perf_counter() - t

    t = time.perf_counter()
    results = localize_all(feature_path, smap, matches_path, query_cams, conf.pnp, progress)
    poses_path, log_path = write_pose_outputs(workdir, results, conf.pnp, query_cams)
    timings["localize"] = time.perf_counter() - t

    title = title or f"dgcloc localize ({conf.matcher}, top-{conf.topk})"
    extra = run_facts(smap, map_path, results, conf)
    extra["images"] = str(scene.images.resolve())
    report_path = workdir / "report.json"
    if scene.gt:
        evaluation = evaluate_poses(
            {r.name: r.cam_from_world for r in results}, scene.gt, list(query_cams),
            scene.thresholds,
        )
        write_report(evaluation, workdir, title=title, units=conf.units, timings=timings,
                     extra=extra)
        print_report(evaluation, title=title, units=conf.units, console=console, timings=timings)
    else:
        record = {"title": title, "units": conf.units, "evaluation": None,
                  "timings": timings, "extra": extra}
        write_text_atomic(report_path, json.dumps(record, indent=2))
    return RunOutputs(workdir, poses_path, log_path, report_path, results, timings)


def scene_from_dataset(inputs) -> Scene:
    """A :class:`Scene` from :func:`dgcloc.datasets.prepare_scene`'s inputs."""

    def build(feature_path: Path, map_path: Path) -> SceneMap:
        smap = inputs.build_map(feature_path)
        smap.save(map_path)
        return smap

    return Scene(
        images=Path(inputs.images), db_names=list(inputs.db_names), queries=inputs.queries,
        build_map=build,
        map_fingerprint=_fingerprint(dataset=inputs.dataset, scene=inputs.scene,
                                     route=inputs.route, sfm=str(inputs.sfm),
                                     images=str(inputs.images)),
        gt=inputs.gt, pairs=inputs.pairs, thresholds=tuple(inputs.protocol.thresholds),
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
