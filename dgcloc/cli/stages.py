"""The stage commands: ``extract``, ``map``, ``pairs``, ``match``, ``localize``, ``report``
(and ``matchers``). Each parses its options, fills in the defaults of a work directory or of
a benchmark scene, and calls the stage's ``main``; the stages are in the library."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from .. import layout
from ..errors import DgclocError
from ..model.config import MATCH_THRESHOLD
from ..verification import DEFAULTS as VERIFY_DEFAULTS
from .common import (
    Bf16,
    Detector,
    MatchThreshold,
    MaxDbImages,
    MaxQueryKeypoints,
    Merge,
    OptWorkdir,
    Weights,
    check_count,
    console,
    found_in_workdir,
    in_workdir,
    matcher_options,
    names,
    newest_in_workdir,
    output,
    refuse_unused,
)


def extract(
    images: Annotated[
        Path | None,
        typer.Option(help="Image root; names are relative to it (default: the folder the "
                          "features file being extended was extracted from)."),
    ] = None,
    workdir: OptWorkdir = None,
    output_path: Annotated[
        Path | None,
        typer.Option("--output", help="features.h5 to write (default: <workdir>/features.h5)."),
    ] = None,
    image_list: Annotated[
        Path | None, typer.Option(help="Only these images (first column of each line).")
    ] = None,
    max_keypoints: Annotated[int, typer.Option(help="Keep the strongest N keypoints.")] = 1024,
    descriptors: Annotated[
        bool, typer.Option(help="Store descriptors (retrieval and the descriptor matchers "
                                "need them).")
    ] = True,
    overwrite: Annotated[bool, typer.Option(help="Re-extract images already in the file.")] = False,
    detector: Detector = "sift",
):
    """Keypoints (SIFT, or XFeat with dgcloc[learned]) with the RGB colour at each, into an
    hloc features.h5."""
    from .. import features

    conf = features.ExtractConfig(detector=detector, max_keypoints=max_keypoints,
                                  keep_descriptors=descriptors)
    path = output(output_path, workdir, layout.FEATURES)
    if images is None:
        images = layout.image_root_of(path)
        if images is None:
            raise DgclocError(f"give --images DIR ({path} does not exist yet)")
    path = features.main(images, path, names(image_list), conf, overwrite)
    console.print(f"features: {path}")


def map_(
    sfm: Annotated[Path | None, typer.Option(help="COLMAP model of the database images.")] = None,
    features: Annotated[
        Path | None, typer.Option(help="features.h5 of the db images (default: in --workdir).")
    ] = None,
    workdir: OptWorkdir = None,
    output_path: Annotated[
        Path | None, typer.Option("--output", help="map.h5 to write (default: in --workdir).")
    ] = None,
    holdout: Annotated[
        list[str] | None,
        typer.Option(help="Leave this image out of the map and write it as a query "
                          "(queries.txt + gt_poses.txt in --workdir). Repeatable."),
    ] = None,
    info: Annotated[
        Path | None, typer.Option(help="Print counts and storage of an existing map.h5.")
    ] = None,
    max_align_px: Annotated[
        float | None,
        typer.Option(help="Drop keypoint-point ties further apart (px); the reference has none."),
    ] = None,
):
    """Descriptor-free map: 3D points with colour, tied to each db image's keypoints."""
    from .. import scene_map

    if info is not None:
        _print_map_info(scene_map.SceneMap.load(info), info)
        return
    if sfm is None:
        raise DgclocError("give --sfm MODEL_DIR (or --info MAP)")
    feature_path = in_workdir(features, workdir, layout.FEATURES, "--features")
    path = output(output_path, workdir, layout.MAP)
    holdout = holdout or []
    smap = scene_map.main(sfm, feature_path, path, exclude=holdout, max_align_px=max_align_px)
    if holdout:
        from ..pipeline import write_holdout_queries

        queries, gt = write_holdout_queries(sfm, holdout, workdir or path.parent)
        console.print(f"held out: {', '.join(holdout)} → {queries}, {gt}")
    _print_map_info(smap, path)


def _print_map_info(smap, path: Path) -> None:
    info = smap.info(path)
    console.print(f"map: {path}")
    console.print(
        f"  {info['points']} points, {info['database_images']} database images, "
        f"{info['observations_aligned']} keypoint-aligned observations "
        f"({info['mean_points_per_image']:.0f} per image, median keypoint-point distance "
        f"{info['median_align_error_px']:.2f} px)"
    )
    console.print(
        f"  storage: {info['file_mb']:.2f} MB on disk (points xyz+rgb "
        f"{info['points_xyz_rgb_mb']:.2f} MB); a descriptor-based map would add "
        f"{info['descriptor_map_mb']:.2f} MB ({info['model_observations']} {smap.detector} "
        f"observations x {info['descriptor_bytes']} B)"
    )


def pairs(
    output_path: Annotated[
        Path | None,
        typer.Option("--output", help="Pair file to write (default: pairs-query.txt, or "
                                      "pairs-db-covis<topk>.txt without --queries, in "
                                      "--workdir)."),
    ] = None,
    workdir: OptWorkdir = None,
    map_path: Annotated[
        Path | None, typer.Option("--map", help="map.h5 (default: in --workdir).")
    ] = None,
    features: Annotated[
        Path | None, typer.Option(help="features.h5, for retrieval (default: in --workdir).")
    ] = None,
    queries: Annotated[
        Path | None, typer.Option(help="Query list: retrieve db images for these queries.")
    ] = None,
    topk: Annotated[int, typer.Option(help="Pairs per image.")] = layout.TOPK,
):
    """Pairs: covisibility between db images, or VLAD retrieval for --queries."""
    from .. import pairs as pairs_stage
    from ..io.text import read_query_list
    from ..log import plural

    check_count("--topk", topk)
    map_file = in_workdir(map_path, workdir, layout.MAP, "--map")
    if queries is None:
        path = output(output_path, workdir, layout.covisibility_pairs(topk))
        retrieval = pairs_stage.main(path, map_file, topk=topk)
    else:
        feature_path = in_workdir(features, workdir, layout.FEATURES, "--features")
        query_names = list(read_query_list(queries))
        path = output(output_path, workdir, layout.QUERY_PAIRS)
        retrieval = pairs_stage.main(path, map_file, feature_path, query_names, topk,
                                     progress=True)
    console.print(f"pairs: {path} ({plural(sum(map(len, retrieval.values())), 'pair', 'pairs')})")


def match(
    queries: Annotated[
        Path | None,
        typer.Option(help="Query list with intrinsics (default: queries.txt in --workdir, as "
                          "`dgcloc map --holdout` writes it)."),
    ] = None,
    workdir: OptWorkdir = None,
    features: Annotated[
        Path | None, typer.Option(help="features.h5 (default: in --workdir).")
    ] = None,
    map_path: Annotated[
        Path | None, typer.Option("--map", help="map.h5 (default: in --workdir).")
    ] = None,
    pairs_path: Annotated[
        Path | None,
        typer.Option("--pairs", help="Retrieval pairs (default: pairs-query.txt in --workdir)."),
    ] = None,
    output_path: Annotated[
        Path | None,
        typer.Option("--output", help="Matches file to write (default: "
                                      "matches-<matcher>.h5 in --workdir)."),
    ] = None,
    matcher: Annotated[str, typer.Option(help="Matcher name (see `dgcloc matchers`).")] = (
        "sift-nn"
    ),
    topk: Annotated[int, typer.Option(help="Database images per query.")] = layout.TOPK,
    weights: Weights = None,
    merge: Merge = "after",
    match_threshold: MatchThreshold = MATCH_THRESHOLD,
    bf16: Bf16 = False,
    max_query_keypoints: MaxQueryKeypoints = None,
    max_db_images: MaxDbImages = None,
):
    """2D-3D matches of each query against the points of its top-k db images."""
    from .. import match as match_stage
    from .. import matchers
    from ..io.text import read_pairs, read_query_list

    check_count("--topk", topk)
    path = output(output_path, workdir, layout.matches(matcher))
    options = matcher_options(matcher, weights, merge, match_threshold, bf16,
                              max_query_keypoints, max_db_images)
    pair_file = in_workdir(pairs_path, workdir, layout.QUERY_PAIRS, "--pairs")
    feature_path = in_workdir(features, workdir, layout.FEATURES, "--features")
    map_file = in_workdir(map_path, workdir, layout.MAP, "--map")
    query_list = found_in_workdir(queries, workdir, layout.QUERIES, "--queries")
    retrieval = read_pairs(pair_file)
    match_stage.main(feature_path, map_file, retrieval, read_query_list(query_list), path,
                     matchers.create(matcher, **options), topk, pairs_source=str(pair_file))
    console.print(f"matches: {path}")



def _rule_defaults(field: str) -> str:
    """``60 for dgcgnn, 4 for sift-nn``: a verification field's per-matcher defaults, read
    from verification.DEFAULTS so the help cannot drift from the rule."""
    return ", ".join(f"{getattr(rule, field):g} for {name}"
                     for name, rule in VERIFY_DEFAULTS.items())

# What stage mode (PnP on a matches file) reads; any other option given is refused.
STAGE_MODE_OPTIONS = frozenset({
    "workdir", "queries", "gt", "matches", "features", "map_path", "output_path", "solver",
    "method", "max_error_px", "iterations", "confidence", "seed", "verify", "min_inliers",
    "min_coverage", "max_rival_ratio", "units"})


def localize(
    ctx: typer.Context,
    workdir: Annotated[
        Path | None,
        typer.Option(help="Folder for outputs; default place of every file (default with "
                          "--scene: outputs/<dataset>/<scene>). Given alone, its newest "
                          "matches-*.h5 is localized."),
    ] = None,
    dataset: Annotated[
        str | None,
        typer.Option(help="Benchmark dataset: 7scenes | cambridge (default: the one with "
                          "--scene)."),
    ] = None,
    scene: Annotated[
        str | None,
        typer.Option(help="Benchmark scene (e.g. chess, KingsCollege), or 'all' of --dataset."),
    ] = None,
    root: Annotated[
        Path | None,
        typer.Option(help="Dataset root (see docs/datasets.md; default: "
                          "$DGCLOC_DATA/<dataset>, else datasets/<dataset>)."),
    ] = None,
    route: Annotated[
        str, typer.Option(help="7Scenes: 'sfm' (Sattler's model) or 'depth' (GoMatch's).")
    ] = "sfm",
    images: Annotated[Path | None, typer.Option(help="Image root (whole run).")] = None,
    sfm: Annotated[Path | None, typer.Option(help="COLMAP model (whole run).")] = None,
    queries: Annotated[
        Path | None,
        typer.Option(help="Query list with intrinsics (stage mode default: the cameras the "
                          "matches file was made with)."),
    ] = None,
    holdout: Annotated[
        list[str] | None, typer.Option(help="Hold this model image out as a query. Repeatable.")
    ] = None,
    pairs_path: Annotated[Path | None, typer.Option("--pairs", help="Given pair file.")] = None,
    gt: Annotated[Path | None, typer.Option(help="Ground-truth poses (hloc format).")] = None,
    matches: Annotated[
        Path | None,
        typer.Option(help="Stage mode: only run PnP on this matches file (default: the newest "
                          "matches-*.h5 in --workdir)."),
    ] = None,
    features: Annotated[
        Path | None, typer.Option(help="features.h5 (stage mode; default: in --workdir).")
    ] = None,
    map_path: Annotated[
        Path | None, typer.Option("--map", help="map.h5 (stage mode; default: in --workdir).")
    ] = None,
    output_path: Annotated[
        Path | None,
        typer.Option("--output", help="Stage mode: poses file to write (default: "
                                      "poses-<matcher>.txt in --workdir, named after the "
                                      "matches file); its log goes beside it."),
    ] = None,
    matcher: Annotated[str, typer.Option(help="Matcher name.")] = "sift-nn",
    topk: Annotated[
        int | None,
        typer.Option(help="Database images per query (default: 10, or the dataset protocol's)."),
    ] = None,
    weights: Weights = None,
    merge: Merge = "after",
    match_threshold: MatchThreshold = MATCH_THRESHOLD,
    bf16: Bf16 = False,
    max_query_keypoints: MaxQueryKeypoints = None,
    max_db_images: MaxDbImages = None,
    solver: Annotated[
        str | None, typer.Option(help="opencv | pycolmap (default: opencv).")
    ] = None,
    method: Annotated[str | None, typer.Option(help="ap3p | p3p (opencv) (default: ap3p).")] = None,
    max_error_px: Annotated[
        float | None,
        typer.Option(help="RANSAC threshold in pixels, divided by the focal length (default: 12)."),
    ] = None,
    iterations: Annotated[
        int | None, typer.Option(help="RANSAC iterations (default: 10000).")
    ] = None,
    confidence: Annotated[
        float | None, typer.Option(help="RANSAC confidence, in (0, 1) (default: 0.9999).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="RANSAC seed (default: 0).")] = None,
    verify: Annotated[
        bool,
        typer.Option(help="Reject poses with weak support (docs/localization_benchmark.md); "
                          "--no-verify writes every estimated pose, hloc-style."),
    ] = True,
    min_inliers: Annotated[
        int | None,
        typer.Option(help="Verification: fewest PnP inliers "
                          f"(default: {_rule_defaults('min_inliers')}).")
    ] = None,
    min_coverage: Annotated[
        float | None,
        typer.Option(help="Verification: least fraction of an 8x8 image grid holding an "
                          f"inlier (default: {_rule_defaults('min_coverage')})."),
    ] = None,
    max_rival_ratio: Annotated[
        float | None,
        typer.Option(help="Verification: largest inlier ratio of the best other pose to this "
                          f"one (default: {_rule_defaults('max_rival_ratio')})."),
    ] = None,
    units: Annotated[str, typer.Option(help="Units of the scene, for reports.")] = "scene units",
    adapt_minutes: Annotated[
        float | None,
        typer.Option(help="dgcgnn, whole run: first adapt the weights to the map's database "
                          "images for this many minutes (`dgcloc adapt`; cached in --workdir)."),
    ] = None,
    detector: Annotated[
        str | None,
        typer.Option(help="Whole run or --dataset/--scene: sift | xfeat (dgcloc[learned]); "
                          "default: the matcher's (xfeat for lighterglue and xfeat-nn), else "
                          "sift."),
    ] = None,
):
    """Estimate query poses (PnP-RANSAC + LM). With --images and --sfm: the whole run.

    With --scene, a benchmark scene: the dataset, its root and the output folder have
    defaults, and the PnP options default to the dataset protocol's (any given one
    overrides it). Otherwise PnP on a matches file (stage mode; with --workdir alone, its
    newest one).
    """
    from ..pnp import configure

    # The PnP options default to None: an option not given keeps the preset's value.
    overrides = {"solver": solver, "method": method, "max_error_px": max_error_px,
                 "iterations": iterations, "confidence": confidence, "seed": seed}

    def options():
        return matcher_options(matcher, weights, merge, match_threshold, bf16,
                               max_query_keypoints, max_db_images)

    def verify_conf():
        """The rule for this matcher on the run's keypoints."""
        from .. import matchers

        keypoints = detector or matchers.native_detector(matcher)
        return _verify(matcher, _adapted(weights, adapt_minutes), keypoints, verify,
                       min_inliers, min_coverage, max_rival_ratio)

    check_count("--topk", topk)
    whole_run = [name for name, value in (("--images", images), ("--sfm", sfm),
                                          ("--holdout", holdout), ("--pairs", pairs_path),
                                          ("--detector", detector))
                 if value]
    dataset_mode = dataset is not None or scene is not None
    if not dataset_mode and (matches is not None or not whole_run):
        refuse_unused(ctx, STAGE_MODE_OPTIONS, "stage mode (PnP on a matches file, which "
                                               "records its matcher and keypoints)")
    else:
        options()  # matcher options that belong to another matcher: refused now
    verify_conf()  # bad thresholds are refused before any work
    if dataset_mode:
        given = [name for name, value in (("--images", images), ("--sfm", sfm),
                                          ("--queries", queries), ("--holdout", holdout),
                                          ("--pairs", pairs_path), ("--gt", gt),
                                          ("--matches", matches)) if value]
        if given:
            option = "--dataset" if dataset is not None else "--scene"
            raise DgclocError(f"{option} takes its inputs from the dataset; {given[0]} "
                              "cannot be given with it")
        if adapt_minutes is not None:
            raise DgclocError("--adapt-minutes is for a whole run on your own scene (--images "
                              "and --sfm); adapt a benchmark scene's map with `dgcloc adapt`")
        _localize_dataset(dataset, scene, root, route, workdir, matcher, options(), topk,
                          overrides, verify_conf(), detector)
        return
    pnp = configure("default", overrides)
    if workdir is None:
        raise DgclocError("give --workdir")
    if matches is None and not whole_run:
        matches = layout.newest(workdir, layout.MATCHES_GLOB)
    if matches is not None and whole_run:
        raise DgclocError(f"{whole_run[0]} is for the whole run; with --matches, give "
                          "--queries, --features, --map (and --gt)")
    if matches is not None:
        from .. import localize as localize_stage
        from ..io.features import features_provenance
        from ..provenance import read_h5_file

        feature_path = in_workdir(features, workdir, layout.FEATURES, "--features")
        rule = localize_stage.recorded_rule(read_h5_file(matches, "match"),
                                            features_provenance(feature_path))
        out = localize_stage.main(
            feature_path, in_workdir(map_path, workdir, layout.MAP, "--map"), matches,
            output_path or layout.poses_for_matches(matches, workdir), queries, pnp,
            _with_thresholds(rule, verify, min_inliers, min_coverage, max_rival_ratio), gt,
            console=console)
        if out.evaluation is not None:
            from ..report import print_report, write_report

            paths = write_report(out.evaluation, layout.report_dir_for(out.poses),
                                 title="dgcloc localize", units=units)
            print_report(out.evaluation, title="dgcloc localize", units=units, console=console)
            console.print(f"report: {paths['md']}")
        return
    if output_path is not None:
        raise DgclocError("--output is for stage mode (--matches); a whole run writes into "
                          "--workdir")
    if images is None or sfm is None:
        raise DgclocError("a whole run needs --images and --sfm (or give --matches)")
    run_options = options()
    from ..pipeline import RunConfig, run
    from ..pnp import localized

    out = run(workdir, images, sfm, queries, holdout or [], pairs_path, gt,
              RunConfig(matcher=matcher, topk=topk or layout.TOPK, pnp=pnp, units=units,
                        matcher_options=run_options, verify=verify_conf(),
                        adapt_minutes=adapt_minutes, detector=detector),
              console=console)
    console.print(f"{localized(out.results)} → {out.poses}")
    console.print(f"report: {out.report}")


def _adapted(weights: Path | None, adapt_minutes: float | None) -> bool:
    """Whether the poses come from scene-adapted weights (they verify with their own rule):
    adapted in this run, or given as --weights."""
    if adapt_minutes is not None:
        return True
    if weights is not None and weights.is_file():
        from ..model import read_adaptation

        return read_adaptation(weights) is not None
    return False


def _verify(matcher: str, adapted: bool, detector: str, enabled: bool, min_inliers: int | None,
            min_coverage: float | None, max_rival_ratio: float | None):
    """The matcher's verification rule on these keypoints, with the thresholds the user gave."""
    from ..verification import default_for

    return _with_thresholds(default_for(matcher, adapted, detector), enabled, min_inliers,
                            min_coverage, max_rival_ratio)


def _with_thresholds(rule, enabled: bool, min_inliers: int | None, min_coverage: float | None,
                     max_rival_ratio: float | None):
    """``rule`` with the thresholds the user gave (and ``--no-verify``)."""
    from dataclasses import replace

    given = {k: v for k, v in (("min_inliers", min_inliers), ("min_coverage", min_coverage),
                               ("max_rival_ratio", max_rival_ratio)) if v is not None}
    if given and not enabled:
        raise DgclocError("--min-inliers / --min-coverage / --max-rival-ratio are "
                          "verification thresholds; they cannot be given with --no-verify")
    return replace(rule, enabled=enabled, **given)


def _localize_dataset(dataset, scene, root, route, workdir, matcher, options, topk, overrides,
                      verify, detector):
    """A benchmark scene (or all of a dataset's) with the dataset protocol's defaults. Runs
    on learned keypoints get their own default output folder (``<scene>-<detector>``)."""
    from ..datasets import BENCHMARK_PROTOCOLS, DATASETS, prepare_scene
    from ..pipeline import run_benchmark_scene
    from ..pnp import configure, localized
    from .data import explain_missing_data

    if scene is None:
        raise DgclocError("--dataset needs --scene")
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
        raise DgclocError(f"{dataset} has no {route!r} route; routes: "
                          f"{', '.join(info.routes)}")
    configure(protocol.pnp, overrides)  # refuse bad options before any scene runs
    root = layout.data_root(dataset, root)
    for name in scenes:
        if workdir is None:
            out = layout.outputs_dir(dataset, name)
            if detector not in (None, "sift"):
                out = out.with_name(f"{out.name}-{detector}")
        else:
            out = workdir if len(scenes) == 1 else workdir / name
        with explain_missing_data(dataset, root, name, route):
            inputs = prepare_scene(dataset, name, root, out, route)
        res = run_benchmark_scene(inputs, out, matcher=matcher, matcher_options=options,
                                  topk=topk, pnp_overrides=overrides, verify=verify,
                                  detector=detector, console=console)
        console.print(f"{localized(res.results)} → {res.poses}")


def report(
    output_path: Annotated[
        Path | None,
        typer.Option("--output", help="Folder for report.json/.md/.png (default with "
                                      "--workdir: report-<tag>/ beside poses-<tag>.txt)."),
    ] = None,
    poses: Annotated[
        Path | None,
        typer.Option(help="Estimated poses (hloc results format; default: the newest "
                          "poses*.txt in --workdir)."),
    ] = None,
    gt: Annotated[
        Path | None,
        typer.Option(help="Ground-truth poses (hloc format; default: gt_poses.txt in "
                          "--workdir, as `dgcloc map --holdout` writes it)."),
    ] = None,
    workdir: Annotated[
        Path | None,
        typer.Option(help="A run's folder: the default place of the poses, their log, the "
                          "ground truth and the report."),
    ] = None,
    run: Annotated[
        list[str] | None,
        typer.Option(help="Across scenes: NAME=WORKDIR of a finished run. Repeatable."),
    ] = None,
    reference: Annotated[
        Path | None, typer.Option(help="JSON {method: {scene: 'cm / deg'}} of reported rows.")
    ] = None,
    pictures: Annotated[int, typer.Option(help="Match pictures per scene (across scenes).")] = 2,
    queries: Annotated[
        Path | None, typer.Option(help="Evaluate these queries (default: all in --gt).")
    ] = None,
    units: Annotated[str, typer.Option(help="Units of the scene.")] = "scene units",
    threshold: Annotated[
        list[str] | None,
        typer.Option(help="Recall threshold 'T,R' (translation in scene units, degrees). "
                          "Repeatable; default 0.05,5 0.25,2 0.5,5 5,10."),
    ] = None,
    title: Annotated[str, typer.Option(help="Report title.")] = "dgcloc report",
    log: Annotated[
        Path | None,
        typer.Option(help="poses_log.json: report the summed PnP time (default with "
                          "--workdir: the log beside the poses, if there)."),
    ] = None,
):
    """Errors under both protocols (hloc and GoMatch/DGC-GNN), recall, tables and plots."""
    if run:
        from ..options import NON_NEGATIVE_INT, check_number
        from ..scenes_report import write_scenes_report

        check_number("--pictures", pictures, NON_NEGATIVE_INT)
        runs = {}
        for item in run:
            name, sep, path = item.partition("=")
            if not sep:
                raise DgclocError(f"--run takes NAME=WORKDIR, got {item!r}")
            runs[name] = Path(path)
        if output_path is None:
            raise DgclocError("give --output (the folder of the report across scenes)")
        md = write_scenes_report(runs, output_path, title=title, reference=reference,
                                 pictures_per_scene=pictures)
        console.print(f"report: {md}")
        return
    if workdir is None and (poses is None or gt is None):
        raise DgclocError("give --poses and --gt (one run; or --workdir W, where they are) or "
                          "--run NAME=WORKDIR (several)")
    from .. import report as report_stage
    from ..evaluation import DEFAULT_THRESHOLDS

    thresholds = DEFAULT_THRESHOLDS
    if threshold:
        try:
            thresholds = tuple(tuple(float(v) for v in s.split(",")) for s in threshold)
            if any(len(t) != 2 or not all(0 < v < math.inf for v in t) for t in thresholds):
                raise ValueError
        except ValueError:
            raise DgclocError("--threshold must be 'T,R' with positive numbers, like 0.25,2; "
                              f"got {' '.join(threshold)}") from None
    if workdir is not None:
        poses = newest_in_workdir(poses, workdir, layout.POSES_GLOB, "--poses")
        gt = found_in_workdir(gt, workdir, layout.GT_POSES, "--gt")
        if log is None and layout.log_for(poses).is_file():
            log = layout.log_for(poses)
        output_path = output_path or layout.report_dir_for(poses)
    if output_path is None:
        raise DgclocError("give --output (or --workdir: the report goes beside the poses)")
    paths = report_stage.main(poses, gt, output_path, queries=names(queries),
                              thresholds=thresholds, title=title, units=units, log=log,
                              console=console)
    console.print(f"report: {paths['md']}")


def list_matchers():
    """List the available matchers."""
    from .. import matchers

    for name in matchers.available():
        console.print(name)
