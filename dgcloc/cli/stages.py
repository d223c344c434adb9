"""The stage commands: ``extract``, ``map``, ``pairs``, ``match``, ``localize``, ``report``
(and ``matchers``). Each parses its options, fills in the defaults of a work directory or of
a benchmark scene, and calls the stage's ``main``; the stages are in the library."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .. import layout
from ..errors import DgclocError
from .common import (
    Bf16,
    Detector,
    MatcherOption,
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
    """Keypoints (SIFT, or XFeat with dgcloc\\[learned]) with the RGB colour at each, into an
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
    ctx: typer.Context,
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
    merge: Merge = None,
    match_threshold: MatchThreshold = None,
    bf16: Bf16 = None,
    max_query_keypoints: MaxQueryKeypoints = None,
    max_db_images: MaxDbImages = None,
    matcher_option: MatcherOption = None,
):
    """2D-3D matches of each query against the points of its top-k db images."""
    from .. import match as match_stage
    from .. import matchers
    from ..io.text import read_pairs, read_query_list

    check_count("--topk", topk)
    path = output(output_path, workdir, layout.matches(matcher))
    options = matcher_options(matcher, ctx.params)
    pair_file = in_workdir(pairs_path, workdir, layout.QUERY_PAIRS, "--pairs")
    feature_path = in_workdir(features, workdir, layout.FEATURES, "--features")
    map_file = in_workdir(map_path, workdir, layout.MAP, "--map")
    query_list = found_in_workdir(queries, workdir, layout.QUERIES, "--queries")
    retrieval = read_pairs(pair_file)
    match_stage.main(feature_path, map_file, retrieval, read_query_list(query_list), path,
                     matchers.create(matcher, **options), topk, pairs_source=str(pair_file))
    console.print(f"matches: {path}")



ReportOutput = Annotated[Path | None, typer.Option(
    "--output", help="Folder for report.json/.md/.png (default with --workdir: report-<tag>/ "
                     "beside poses-<tag>.txt).")]
ReportPoses = Annotated[Path | None, typer.Option(
    help="Estimated poses (hloc results format; default: the newest poses*.txt in --workdir).")]
ReportGt = Annotated[Path | None, typer.Option(
    help="Ground-truth poses (hloc format; default: gt_poses.txt in --workdir, as `dgcloc map "
         "--holdout` writes it).")]
ReportWorkdir = Annotated[Path | None, typer.Option(
    help="A run's folder: the default place of the poses, their log, the ground truth and the "
         "report.")]
ReportRuns = Annotated[list[str] | None, typer.Option(
    help="Across scenes: NAME=WORKDIR of a finished run. Repeatable.")]
ReportReference = Annotated[Path | None, typer.Option(
    help="JSON {method: {scene: 'cm / deg'}} of reported rows.")]
ReportPictures = Annotated[int, typer.Option(help="Match pictures per scene (across scenes).")]
ReportQueries = Annotated[Path | None, typer.Option(
    help="Evaluate these queries (default: all in --gt).")]
ReportThresholds = Annotated[list[str] | None, typer.Option(
    help="Recall threshold 'T,R' (translation in scene units, degrees). Repeatable; default "
         "0.05,5 0.25,2 0.5,5 5,10.")]
ReportLog = Annotated[Path | None, typer.Option(
    help="poses_log.json: report the summed PnP time (default with --workdir: the log beside "
         "the poses, if there).")]


def report(
    output_path: ReportOutput = None,
    poses: ReportPoses = None,
    gt: ReportGt = None,
    workdir: ReportWorkdir = None,
    run: ReportRuns = None,
    reference: ReportReference = None,
    pictures: ReportPictures = 2,
    queries: ReportQueries = None,
    units: Annotated[str, typer.Option(help="Units of the scene.")] = "scene units",
    threshold: ReportThresholds = None,
    title: Annotated[str, typer.Option(help="Report title.")] = "dgcloc report",
    log: ReportLog = None,
):
    """Errors under both protocols (hloc and GoMatch/DGC-GNN), recall, tables and plots."""
    from ..evaluation import parse_thresholds

    if run:
        from ..options import NON_NEGATIVE_INT, check_number
        from ..scenes_report import parse_runs, write_scenes_report

        check_number("--pictures", pictures, NON_NEGATIVE_INT)
        runs = parse_runs(run)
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

    thresholds = parse_thresholds(threshold or ())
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
    """List the available matchers, each with the options its config declares (give them as
    their named flags, or as --matcher-option KEY=VALUE)."""
    from dataclasses import MISSING, fields

    from .. import matchers

    for name in matchers.available():
        options = ", ".join(f"{f.name}={f.default}" for f in fields(matchers.config_of(name))
                            if f.default is not MISSING)
        console.print(f"{name}: {options}", highlight=False, soft_wrap=True)
