"""A whole localization run: every stage in one work directory, reusing finished ones.

:func:`run` takes a generic scene: an image folder, a COLMAP model of the database images
(read once), queries (a list with intrinsics, or images held out of the model), optionally a
pair file and ground truth. :func:`run_benchmark_scene` takes a benchmark scene under its
protocol; both go through :func:`run_scene`, which calls each stage's module.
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
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from rich.console import Console

from . import features as extract_stage
from . import layout, matchers, scene_map
from . import match as match_stage
from . import pairs as pairs_stage
from .distributed import ClusterConfig
from .errors import DgclocError
from .evaluation import check_gt_coverage, evaluate_poses
from .geometry import Camera, Rigid3d
from .io.atomic import write_text_atomic
from .io.colmap import holdout_queries, read_model
from .io.features import list_h5_names
from .io.text import read_pairs, read_poses, read_query_list, write_poses, write_query_list
from .localize import localize_all, write_pose_outputs
from .log import logger, plural
from .options import COUNT, POSITIVE, bounded, check_fields
from .pnp import PnPConfig, PoseResult, configure
from .provenance import (
    Provenance,
    existing_fingerprint,
    file_digest,
    fingerprint,
    read_h5_file,
)
from .report import JSON_NAME, load_report, print_report, write_report
from .scene import Scene, scene_of_model
from .scene_map import SceneMap
from .verification import VerifyConfig, default_for


@dataclass
class RunConfig:
    matcher: str = "sift-nn"
    matcher_options: dict = field(default_factory=dict)
    topk: int = bounded(layout.TOPK, COUNT)
    max_keypoints: int = bounded(1024, COUNT)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    verify: VerifyConfig | None = None  # None: the matcher's rule (verification.DEFAULTS)
    # changes to the matcher's rule (enabled, thresholds) when ``verify`` is None: the rule
    # itself depends on whether the run adapts the weights
    verify_changes: dict = field(default_factory=dict)
    units: str = "scene units"
    # dgcgnn: adapt the weights to the map's database images first (dgcloc.adapt), cached in
    # the work directory under the map's fingerprint. None: by the map's size
    # (adapt.adapts_by_default), unless weights are given; False: zero-shot.
    adapt: bool | None = None
    # the adaptation's budget (None: adapt.DEFAULT_MINUTES); given, the run adapts
    adapt_minutes: float | None = bounded(None, POSITIVE, "--adapt-minutes")
    # Keypoints (features.DETECTORS); None: the matcher's own (xfeat for lighterglue and
    # xfeat-nn), else sift.
    detector: str | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if (self.adapt or self.adapt_minutes is not None) and self.matcher != "dgcgnn":
            raise DgclocError(f"--adapt / --adapt-minutes adapt DGC-GNN; they cannot be given "
                              f"with --matcher {self.matcher}")
        if self.adapt is False and self.adapt_minutes is not None:
            raise DgclocError("--adapt-minutes is the budget of an adaptation; it cannot be "
                              "given with --no-adapt")
        needed = matchers.required_detector(self.matcher)
        if self.detector is None:
            self.detector = matchers.native_detector(self.matcher)
        extract_stage.ExtractConfig(detector=self.detector)  # an unknown one is refused now
        if needed is not None and needed != self.detector:
            raise DgclocError(f"--matcher {self.matcher} matches {needed} descriptors; it "
                              f"cannot be given with --detector {self.detector}")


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
        self.path = workdir / layout.STAGES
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


def write_holdout_queries(model_dir: Path, names: Sequence[str], folder: Path) -> tuple[Path, Path]:
    """``queries.txt`` and ``gt_poses.txt`` of images held out of a model, in ``folder``:
    what the stages after a map built with ``--holdout`` localize and are scored against."""
    cameras, gt = holdout_queries(model_dir, names)
    queries, gt_path = Path(folder) / layout.QUERIES, Path(folder) / layout.GT_POSES
    write_query_list(queries, cameras)
    write_poses(gt_path, gt)
    return queries, gt_path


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
    cluster: ClusterConfig | None = None,
) -> RunOutputs:
    """Run extract → map → pairs → match → localize (→ report) on a generic scene (the
    queries on ``cluster``, when given)."""
    console = console or Console()
    holdout = list(holdout)
    gt_poses: dict[str, Rigid3d] = {}
    if holdout and queries is not None:
        raise DgclocError("give either --queries or --holdout, not both")
    model = None  # the COLMAP model, read once for the whole run
    if holdout:
        model = read_model(sfm)
        query_cams, gt_poses = holdout_queries(sfm, holdout, model)
    elif queries is not None:
        query_cams = read_query_list(queries)
    else:
        raise DgclocError("give --queries LIST or --holdout NAME")
    if gt is not None:
        gt_poses = read_poses(gt)
        check_gt_coverage(query_cams, gt_poses, gt)
    retrieval = None
    if pairs is not None:
        retrieval = pairs_stage.for_queries(read_pairs(pairs), query_cams, pairs)
    scene = scene_of_model(images, sfm, query_cams, gt_poses, holdout, model, progress)
    scene.pairs = retrieval
    in_model = sorted(set(query_cams) & set(scene.db_names))
    if in_model:
        logger.warning(
            f"{plural(len(in_model), 'query is a database image', 'queries are database images')}"
            f" of the model (e.g. {in_model[0]}), so the map still holds their own points; use "
            "--holdout to localize model images honestly")
    return run_scene(scene, workdir, conf, title, progress, console, cluster)


@dataclass
class StageFiles:
    """What the stages before matching left in a work directory: the features, the map and
    the retrieval, each reused only when its recorded provenance is what this run would make."""

    features: Path
    features_prov: Provenance
    map_path: Path
    map_prov: Provenance
    smap: SceneMap
    pairs: Path
    retrieval: dict[str, list[str]]

    def lists(self, topk: int, queries: Mapping[str, Camera]) -> dict[str, list[str]]:
        """Each query's first ``topk`` retrieved db images that the map holds."""
        return match_stage.topk_lists(self.retrieval, queries, self.smap, topk, str(self.pairs))


def prepare_stages(
    scene: Scene,
    workdir: Path,
    detector: str = "sift",
    max_keypoints: int = 1024,
    topk: int = layout.TOPK,
    progress: bool = True,
    suffix: str = "",
    timings: dict[str, float] | None = None,
) -> StageFiles:
    """extract → map → pairs for ``scene`` in ``workdir``: the one engine the whole run, the
    localization benchmark and the demo's capture case share. ``suffix`` keeps a second
    detector's files beside the first's (``features-xfeat.h5``); ``timings`` gets each
    stage's seconds."""
    timings = {} if timings is None else timings
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    queries = scene.queries

    t = time.perf_counter()
    feature_path = workdir / layout.with_suffix(layout.FEATURES, suffix)
    extract_conf = extract_stage.with_max_keypoints(extract_stage.confs[detector], max_keypoints)
    features_prov = extract_stage.provenance(scene.images, extract_conf)
    fresh = existing_fingerprint(feature_path, "extract") == features_prov.fingerprint
    wanted = sorted(set(scene.db_names) | set(queries))
    if not fresh or set(wanted) - set(list_h5_names(feature_path)):
        extract_stage.main(scene.images, feature_path, wanted, extract_conf,
                           overwrite=not fresh, progress=progress)
    timings["extract"] = time.perf_counter() - t

    t = time.perf_counter()
    map_path = workdir / layout.with_suffix(layout.MAP, suffix)
    map_prov = scene_map.map_provenance(scene.map_settings, features_prov)
    if existing_fingerprint(map_path, "map") == map_prov.fingerprint:
        smap = SceneMap.load(map_path)
    else:
        smap = scene.build_map(feature_path)
        smap.provenance = map_prov
        smap.save(map_path)
    timings["map"] = time.perf_counter() - t

    t = time.perf_counter()
    pairs_path = workdir / layout.with_suffix(layout.QUERY_PAIRS, suffix)
    book = _PairsBook(workdir)
    if scene.pairs is not None:
        retrieval = pairs_stage.main(pairs_path, smap, queries=list(queries), given=scene.pairs)
        book.record(pairs_path, fingerprint(given=retrieval))
    else:
        fp_pairs = fingerprint(map=map_prov.fingerprint, queries=sorted(queries), topk=topk)
        if not book.fresh(pairs_path, fp_pairs):
            pairs_stage.main(pairs_path, smap, feature_path, list(queries), topk)
            book.record(pairs_path, fp_pairs)
        retrieval = read_pairs(pairs_path)
    timings["pairs"] = time.perf_counter() - t
    return StageFiles(feature_path, features_prov, map_path, map_prov, smap, pairs_path,
                      retrieval)


def matches_fresh(stage: StageFiles, matcher, topk: int, queries: Mapping[str, Camera],
                  matches_path: Path) -> bool:
    """Whether ``matches_path`` holds what ``matcher`` would make of these queries now."""
    expected = match_stage.provenance(stage.features_prov, stage.smap,
                                      stage.lists(topk, queries), matcher, topk, queries)
    return existing_fingerprint(matches_path, "match") == expected.fingerprint


def run_scene(
    scene: Scene,
    workdir: Path,
    conf: RunConfig | None = None,
    title: str | None = None,
    progress: bool = True,
    console: Console | None = None,
    cluster: ClusterConfig | None = None,
) -> RunOutputs:
    """Every stage of one run in ``workdir``, reusing a stage file only when its recorded
    provenance is exactly what this run would make (not merely when it exists). With a
    ``cluster``, the queries are matched and localized on it (:mod:`dgcloc.distributed`),
    with the serial run's outputs."""
    conf = conf or RunConfig()
    console = console or Console()
    workdir = Path(workdir)
    if cluster is not None and cluster.distributed:
        from .distributed import require_dask

        require_dask()  # without the extra: one line, before any work
    refuse_other_run(workdir, conf)
    timings: dict[str, float] = {}
    query_cams = scene.queries
    stage = prepare_stages(scene, workdir, conf.detector, conf.max_keypoints, conf.topk,
                           progress, timings=timings)
    t = time.perf_counter()
    options = dict(conf.matcher_options)
    minutes = adaptation_minutes(conf, scene, stage.smap)
    if minutes is not None:
        options["weights"] = adapted_weights(scene, workdir, stage.map_prov.fingerprint,
                                             minutes, options.get("weights"),
                                             progress, console)
        timings["adapt"] = time.perf_counter() - t
        console.print(f"adaptation: {timings['adapt']:.0f} s (the first run of a map trains, "
                      "a later one reuses its weights)")
        t = time.perf_counter()
    matcher = matchers.create(conf.matcher, **options)
    matches_path = workdir / layout.matches(conf.matcher)
    verify = conf.verify or replace(
        default_for(conf.matcher, match_stage.adapted_rule_applies(matcher, query_cams),
                    conf.detector),
        **conf.verify_changes)
    fresh = matches_fresh(stage, matcher, conf.topk, query_cams, matches_path)
    last_stage = "localize"
    if cluster is not None and cluster.distributed:
        results, inputs = _on_cluster(cluster, stage, matcher, conf, query_cams, matches_path,
                                      verify, fresh, progress, console, timings)
        t, last_stage = time.perf_counter(), "write poses"
    else:
        if not fresh:
            match_stage.main(stage.features, stage.smap, stage.lists(conf.topk, query_cams),
                             query_cams, matches_path, matcher, conf.topk, progress)
        timings["match"] = time.perf_counter() - t
        t = time.perf_counter()
        results, inputs = localize_all(stage.features, stage.smap, matches_path, query_cams,
                                       conf.pnp, progress, verify)
    poses_path, log_path = write_pose_outputs(workdir / layout.POSES, results, conf.pnp,
                                              query_cams, inputs, verify)
    timings[last_stage] = time.perf_counter() - t

    title = title or f"dgcloc localize ({conf.matcher}, top-{conf.topk})"
    extra = run_facts(stage.smap, stage.map_path, results, conf)
    extra["images"] = str(scene.images.resolve())
    extra["provenance"] = inputs
    report_path = workdir / JSON_NAME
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


def _on_cluster(cluster: ClusterConfig, stage: StageFiles, matcher, conf: RunConfig,
                queries: Mapping[str, Camera], matches_path: Path, verify: VerifyConfig,
                fresh: bool, progress: bool, console: Console,
                timings: dict[str, float]) -> tuple[list[PoseResult], dict[str, str]]:
    """Match (unless the matches file is fresh) and localize every query on the cluster: the
    serial run's matches file, poses and inputs. ``timings`` gets the cluster's start, the
    shipping of the map and the matcher (``ship``), and the queries' (``match + localize``)."""
    from .distributed import cluster_client, run_on_cluster

    t = time.perf_counter()
    with cluster_client(cluster, console) as client:
        timings["cluster_start"] = time.perf_counter() - t
        t = time.perf_counter()
        out = run_on_cluster(client, stage.features, stage.smap, matcher,
                             stage.lists(conf.topk, queries), queries, matches_path, conf.topk,
                             conf.pnp, verify, reuse_matches=fresh, progress=progress,
                             timings=timings)
        timings["match + localize"] = time.perf_counter() - t - timings.get("ship", 0.0)
    return out


def refuse_other_run(workdir: Path, conf: RunConfig) -> None:
    """A whole run's fixed-name outputs (``poses.txt``, ``report.json``, ``features.h5``) are
    one run's: a run of another matcher or detector in the same work directory is refused
    before any work, rather than replacing them (stage commands name theirs by matcher)."""
    this = f"{conf.matcher} on {conf.detector} keypoints"
    report = workdir / JSON_NAME
    if report.is_file():
        try:
            extra = load_report(report).get("extra") or {}
        except DgclocError:
            extra = {}  # not a report we wrote: the run replaces it as before
        held = (extra.get("matcher"), extra.get("detector", "sift"))
        if held[0] is not None and held != (conf.matcher, conf.detector):
            raise DgclocError(f"holds the whole run of {held[0]} on {held[1]} keypoints "
                              f"({layout.POSES}, {JSON_NAME}); a run of {this} needs another "
                              "--workdir, or remove that run's files", workdir)
    features = workdir / layout.FEATURES
    if features.is_file():
        try:
            detector = extract_stage.detector_of(read_h5_file(features, "extract").settings)
        except DgclocError:
            return  # not a features file we wrote: the extract stage refuses or rebuilds it
        if detector != conf.detector:
            raise DgclocError(f"holds {detector} keypoints; a run of {this} would replace them: "
                              "give another --workdir, or remove it", features)


def adaptation_minutes(conf: RunConfig, scene: Scene, smap: SceneMap) -> float | None:
    """The minutes DGC-GNN is adapted to this map before matching; None: zero-shot. Asked
    for (``adapt``, ``adapt_minutes``), it adapts; not asked, it adapts the shipped weights
    to a map of at least ``adapt.ADAPT_FROM_DB_IMAGES`` database images with a model to
    train on (docs/localization_benchmark.md, "Scene adaptation: where it pays")."""
    from . import adapt

    if conf.matcher != "dgcgnn" or conf.adapt is False:
        return None
    if conf.adapt or conf.adapt_minutes is not None:
        return conf.adapt_minutes or adapt.DEFAULT_MINUTES
    if conf.matcher_options.get("weights") is not None or scene.sfm is None \
            or not adapt.adapts_by_default(smap.num_images):
        return None
    logger.warning(
        f"the map has {smap.num_images} database images (≥ {adapt.ADAPT_FROM_DB_IMAGES}): "
        f"DGC-GNN is adapted to it for {adapt.DEFAULT_MINUTES:g} minutes first, once per map "
        "(--no-adapt: zero-shot)")
    return adapt.DEFAULT_MINUTES


def adapted_weights(scene: Scene, workdir: Path, map_fingerprint: str, minutes: float,
                    start: Path | None, progress: bool, console: Console) -> Path:
    """DGC-GNN weights adapted to the scene's map (``adapted-<map>-<N>min.pt`` in the work
    directory; an existing one of the same run and budget is reused)."""
    from . import adapt

    if scene.sfm is None:
        raise DgclocError("--adapt-minutes needs the map's SfM model (this route builds the "
                          "map without one)")
    weights = workdir / f"adapted-{map_fingerprint[:12]}-{minutes:g}min.pt"
    adapt.main(scene.images, scene.sfm, weights,
               adapt.AdaptConfig(weights=start, minutes=minutes), scene.holdout,
               workdir=workdir / "adapt", progress=progress, console=console)
    return weights


def run_benchmark_scene(
    scene: Scene,
    workdir: Path,
    *,
    matcher: str = "sift-nn",
    matcher_options: Mapping | None = None,
    topk: int | None = None,
    pnp_overrides: Mapping[str, object] | None = None,
    verify: VerifyConfig | None = None,
    detector: str | None = None,
    progress: bool = True,
    console: Console | None = None,
    cluster: ClusterConfig | None = None,
) -> RunOutputs:
    """One dataset scene (:func:`dgcloc.datasets.prepare_scene`) under its protocol: the
    protocol's top-k and PnP preset, with the options the user gave on top, so the numbers
    are the protocol's unless asked otherwise. ``detector`` as in :class:`RunConfig`; the
    sfm route re-triangulates the model on learned keypoints."""
    console = console or Console()
    protocol = scene.protocol
    if protocol is None:
        raise DgclocError("a benchmark run needs a dataset scene (dgcloc.datasets."
                          "prepare_scene), whose protocol it follows")
    conf = RunConfig(matcher=matcher, matcher_options=dict(matcher_options or {}),
                     topk=topk if topk is not None else protocol.topk,
                     pnp=configure(protocol.pnp, pnp_overrides), units=scene.units,
                     verify=verify, detector=detector,
                     adapt=False)  # a paper's protocol is zero-shot, so numbers compare
    console.print(f"[bold]{scene.dataset} / {scene.name}[/] ({protocol.name}, route "
                  f"{scene.route}, {conf.detector} keypoints)")
    scene = replace(scene, notes=[
        *scene.notes, f"keypoints: {conf.detector}, at most {conf.max_keypoints} "
                      f"(the protocol's published numbers: {protocol.detector})"])
    return run_scene(scene, workdir, conf,
                     title=f"{scene.dataset} {scene.name} ({matcher}, {protocol.name})",
                     progress=progress, console=console, cluster=cluster)


def run_dataset(
    dataset: str | None,
    scene: str,
    root: Path | None = None,
    route: str = "sfm",
    workdir: Path | None = None,
    *,
    matcher: str = "sift-nn",
    matcher_options: Mapping | None = None,
    topk: int | None = None,
    pnp_overrides: Mapping[str, object] | None = None,
    verify: VerifyConfig | None = None,
    detector: str | None = None,
    progress: bool = True,
    console: Console | None = None,
    cluster: ClusterConfig | None = None,
) -> list[RunOutputs]:
    """A benchmark scene of ``dataset`` (the one its name belongs to, when None), or
    ``scene='all'`` of them, each under :func:`run_benchmark_scene`. Outputs default to
    ``outputs/<dataset>/<scene>``; a run on learned keypoints to ``<scene>-<detector>``."""
    from .datasets import BENCHMARK_PROTOCOLS, DATASETS, prepare_scene
    from .datasets.check import explain_missing_data

    if dataset is None:
        if scene == "all":
            raise DgclocError(f"--scene all needs --dataset ({', '.join(DATASETS)})")
        dataset = layout.dataset_of(scene)
    if dataset not in DATASETS:
        raise DgclocError(f"unknown dataset {dataset!r}; datasets: {', '.join(DATASETS)}")
    info = DATASETS[dataset]
    scenes = info.evaluated_scenes if scene == "all" else [info.scene(scene)]
    protocol = BENCHMARK_PROTOCOLS.get((dataset, route))
    if protocol is None:
        raise DgclocError(f"{dataset} has no {route!r} route; routes: {', '.join(info.routes)}")
    configure(protocol.pnp, pnp_overrides)  # refuse bad options before any scene runs
    root = layout.data_root(dataset, root)
    console = console or Console()
    outputs = []
    for name in scenes:
        if workdir is None:
            out = layout.outputs_dir(dataset, name)
            if detector not in (None, "sift"):
                out = out.with_name(f"{out.name}-{detector}")
        else:
            out = workdir if len(scenes) == 1 else workdir / name
        with explain_missing_data(dataset, root, name, route, console):
            dataset_scene = prepare_scene(dataset, name, root, out, route)
        outputs.append(run_benchmark_scene(
            dataset_scene, out, matcher=matcher, matcher_options=matcher_options, topk=topk,
            pnp_overrides=pnp_overrides, verify=verify, detector=detector, progress=progress,
            console=console, cluster=cluster))
    return outputs


def localize_matches(
    matches: Path,
    features: Path,
    map_path: Path,
    output: Path | None = None,
    queries: Path | None = None,
    pnp: PnPConfig | None = None,
    thresholds: Mapping[str, float] | None = None,
    verify: bool = True,
    gt: Path | None = None,
    units: str = "scene units",
    console: Console | None = None,
):
    """Stage mode: PnP on a matches file, verified by the rule of what the file records (its
    matcher, adapted weights, the features' keypoints) with ``thresholds`` on top; with ground
    truth, the report beside the poses (its folder in the outputs' ``report``)."""
    from .io.features import features_provenance
    from .localize import main as localize_main
    from .localize import recorded_rule
    from .provenance import read_h5_file

    rule = recorded_rule(read_h5_file(matches, "match"), features_provenance(features))
    rule = replace(rule, enabled=verify, **dict(thresholds or {}))
    out = localize_main(features, map_path, matches,
                        output or layout.poses_for_matches(matches, Path(matches).parent),
                        queries, pnp, rule, gt, console=console)
    report = None
    if out.evaluation is not None:
        report = write_report(out.evaluation, layout.report_dir_for(out.poses),
                              title="dgcloc localize", units=units)
    return out, report


def run_facts(smap: SceneMap, map_path: Path | None, results, conf: RunConfig) -> dict:
    info = smap.info(map_path if map_path is not None and map_path.exists() else None)
    return {
        "matcher": conf.matcher,
        "detector": conf.detector,
        "topk": conf.topk,
        "pnp": asdict(conf.pnp),
        "n_queries": len(results),
        "n_localized": sum(r.success for r in results),
        "mean_matches": sum(r.num_matches for r in results) / max(len(results), 1),
        "mean_inliers": sum(r.num_inliers for r in results) / max(len(results), 1),
        "map": info,
    }
