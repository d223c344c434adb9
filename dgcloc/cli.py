"""``dgcloc`` command line: a thin layer over the library, one subcommand per stage."""

from __future__ import annotations

import logging
import math
import signal
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from .errors import DgclocError

app = typer.Typer(
    help="Descriptor-free 2D-3D matching (DGC-GNN) and visual localization on a CPU.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()

Workdir = Annotated[Path, typer.Option(help="Folder for outputs (created if missing).")]
OptWorkdir = Annotated[
    Path | None, typer.Option(help="Folder for outputs; default place of every file.")
]
Images = Annotated[Path, typer.Option(help="Image root; names are relative to it.")]
Sfm = Annotated[Path, typer.Option(help="COLMAP model (binary or text) of the database images.")]


Weights = Annotated[
    Path | None, typer.Option(help="DGC-GNN weights (dgcloc format or the authors' .ckpt).")
]
Merge = Annotated[
    str, typer.Option(help="DGC-GNN merge mode: 'after' (per db image) or 'before' (pooled).")
]
MatchThreshold = Annotated[
    float, typer.Option(help="DGC-GNN classifier threshold θ (0.7 suits Cambridge).")
]
Bf16 = Annotated[bool, typer.Option(help="DGC-GNN in bfloat16 autocast (faster on AMX CPUs).")]


def _matcher_options(matcher: str, weights, merge, match_threshold, bf16) -> dict:
    """The matcher's options, checked now (before any stage runs) by building its config."""
    from .matchers.dgcgnn import DGCGNNMatcherConfig

    conf = DGCGNNMatcherConfig(weights=weights, merge=merge, threshold=match_threshold,
                               bf16=bf16)
    if matcher != "dgcgnn":
        given = [opt for opt, value, default in (
            ("--weights", conf.weights, None), ("--merge", conf.merge, "after"),
            ("--match-threshold", conf.threshold, 0.5), ("--bf16", conf.bf16, False))
            if value != default]
        if given:
            raise DgclocError(f"{given[0]} is a DGC-GNN option; give --matcher dgcgnn, or "
                              f"leave it out for {matcher}")
        return {}
    return {"weights": weights, "merge": merge, "threshold": match_threshold, "bf16": bf16}


def _path(given: Path | None, workdir: Path | None, default: str, option: str) -> Path:
    """``given``, or ``default`` inside ``--workdir``; ``option`` is how to give it directly."""
    if given is not None:
        return given
    if workdir is None:
        raise DgclocError(f"give {option} or --workdir (where {default} is)")
    return workdir / default


def _out(path: Path | None, workdir: Path | None, default: str) -> Path:
    return _path(path, workdir, default, "--output")


def _names(path: Path | None) -> list[str] | None:
    """Image names of a list file (first column), checked like every other image name."""
    if path is None:
        return None
    from .io.text import read_image_list

    return read_image_list(path)


def _plural(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


@app.command()
def extract(
    images: Images,
    workdir: OptWorkdir = None,
    output: Annotated[Path | None, typer.Option(help="features.h5 to write.")] = None,
    image_list: Annotated[
        Path | None, typer.Option(help="Only these images (first column of each line).")
    ] = None,
    max_keypoints: Annotated[int, typer.Option(help="Keep the strongest N keypoints.")] = 1024,
    descriptors: Annotated[
        bool, typer.Option(help="Store SIFT descriptors (retrieval and sift-nn need them).")
    ] = True,
    overwrite: Annotated[bool, typer.Option(help="Re-extract images already in the file.")] = False,
):
    """SIFT keypoints (OpenCV) with the RGB colour at each, into an hloc features.h5."""
    from . import features

    conf = features.ExtractConfig(max_keypoints=max_keypoints, keep_descriptors=descriptors)
    path = features.main(images, _out(output, workdir, "features.h5"), _names(image_list), conf,
                         overwrite)
    console.print(f"features: {path}")


@app.command("map")
def map_(
    sfm: Annotated[Path | None, typer.Option(help="COLMAP model of the database images.")] = None,
    features: Annotated[Path | None, typer.Option(help="features.h5 of the db images.")] = None,
    workdir: OptWorkdir = None,
    output: Annotated[Path | None, typer.Option(help="map.h5 to write.")] = None,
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
    from . import scene_map

    if info is not None:
        _print_map_info(scene_map.SceneMap.load(info), info)
        return
    if sfm is None:
        raise DgclocError("give --sfm MODEL_DIR (or --info MAP)")
    feature_path = _path(features, workdir, "features.h5", "--features")
    path = _out(output, workdir, "map.h5")
    holdout = holdout or []
    smap = scene_map.main(sfm, feature_path, path, exclude=holdout, max_align_px=max_align_px)
    if holdout:
        from .io.text import write_poses, write_query_list
        from .pipeline import holdout_queries

        cams, gt = holdout_queries(sfm, holdout)
        base = workdir or path.parent
        write_query_list(base / "queries.txt", cams)
        write_poses(base / "gt_poses.txt", gt)
        console.print(f"held out: {', '.join(holdout)} → {base / 'queries.txt'}, "
                      f"{base / 'gt_poses.txt'}")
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
        f"{info['descriptor_map_mb']:.2f} MB ({info['model_observations']} SIFT observations "
        "x 128 B)"
    )


@app.command()
def pairs(
    output: Annotated[Path | None, typer.Option(help="Pair file to write.")] = None,
    workdir: OptWorkdir = None,
    map_path: Annotated[Path | None, typer.Option("--map", help="map.h5")] = None,
    features: Annotated[Path | None, typer.Option(help="features.h5 (for retrieval).")] = None,
    queries: Annotated[
        Path | None, typer.Option(help="Query list: retrieve db images for these queries.")
    ] = None,
    topk: Annotated[int, typer.Option(help="Pairs per image.")] = 10,
):
    """Pairs: covisibility between db images, or VLAD retrieval for --queries."""
    from . import pairs as pairs_stage
    from .io.text import read_query_list
    from .match import load_inputs
    from .options import COUNT, check_number
    from .scene_map import SceneMap

    check_number("--topk", topk, COUNT)
    map_file = _path(map_path, workdir, "map.h5", "--map")
    if queries is None:
        smap = SceneMap.load(map_file)
        retrieval = pairs_stage.covisibility_pairs(smap, topk)
        path = _out(output, workdir, f"pairs-db-covis{topk}.txt")
    else:
        feature_path = _path(features, workdir, "features.h5", "--features")
        names = list(read_query_list(queries))
        _, smap = load_inputs(feature_path, map_file)
        retrieval = pairs_stage.retrieval_pairs(feature_path, names, smap.image_names, topk,
                                                progress=True)
        path = _out(output, workdir, "pairs-query.txt")
    pairs_stage.main(path, retrieval)
    console.print(f"pairs: {path} ({_plural(sum(map(len, retrieval.values())), 'pair', 'pairs')})")


@app.command()
def match(
    queries: Annotated[Path, typer.Option(help="Query list with intrinsics.")],
    workdir: OptWorkdir = None,
    features: Annotated[Path | None, typer.Option(help="features.h5")] = None,
    map_path: Annotated[Path | None, typer.Option("--map", help="map.h5")] = None,
    pairs_path: Annotated[Path | None, typer.Option("--pairs", help="Retrieval pairs.")] = None,
    output: Annotated[Path | None, typer.Option(help="Matches file to write.")] = None,
    matcher: Annotated[str, typer.Option(help="Matcher name (see `dgcloc matchers`).")] = (
        "sift-nn"
    ),
    topk: Annotated[int, typer.Option(help="Database images per query.")] = 10,
    weights: Weights = None,
    merge: Merge = "after",
    match_threshold: MatchThreshold = 0.5,
    bf16: Bf16 = False,
):
    """2D-3D matches of each query against the points of its top-k db images."""
    from . import match as match_stage
    from . import matchers
    from .io.text import read_pairs, read_query_list
    from .options import COUNT, check_number

    check_number("--topk", topk, COUNT)
    path = _out(output, workdir, f"matches-{matcher}.h5")
    options = _matcher_options(matcher, weights, merge, match_threshold, bf16)
    pair_file = _path(pairs_path, workdir, "pairs-query.txt", "--pairs")
    match_stage.main(
        _path(features, workdir, "features.h5", "--features"),
        _path(map_path, workdir, "map.h5", "--map"),
        read_pairs(pair_file), read_query_list(queries), path,
        matchers.create(matcher, **options), topk, pairs_source=str(pair_file),
    )
    console.print(f"matches: {path}")


@app.command()
def localize(
    workdir: OptWorkdir = None,
    dataset: Annotated[
        str | None, typer.Option(help="Benchmark dataset: 7scenes | cambridge.")
    ] = None,
    scene: Annotated[
        str | None, typer.Option(help="Scene of --dataset (e.g. chess, KingsCollege) or 'all'.")
    ] = None,
    root: Annotated[Path | None, typer.Option(help="Dataset root (see docs/datasets.md).")] = None,
    route: Annotated[
        str, typer.Option(help="7Scenes: 'sfm' (Sattler's model) or 'depth' (GoMatch's).")
    ] = "sfm",
    images: Annotated[Path | None, typer.Option(help="Image root (whole run).")] = None,
    sfm: Annotated[Path | None, typer.Option(help="COLMAP model (whole run).")] = None,
    queries: Annotated[Path | None, typer.Option(help="Query list with intrinsics.")] = None,
    holdout: Annotated[
        list[str] | None, typer.Option(help="Hold this model image out as a query. Repeatable.")
    ] = None,
    pairs_path: Annotated[Path | None, typer.Option("--pairs", help="Given pair file.")] = None,
    gt: Annotated[Path | None, typer.Option(help="Ground-truth poses (hloc format).")] = None,
    matches: Annotated[
        Path | None,
        typer.Option(help="Stage mode: only run PnP on this matches file (needs --queries)."),
    ] = None,
    features: Annotated[Path | None, typer.Option(help="features.h5 (stage mode).")] = None,
    map_path: Annotated[Path | None, typer.Option("--map", help="map.h5 (stage mode).")] = None,
    output: Annotated[
        Path | None,
        typer.Option(help="Stage mode: poses file to write (default: poses-<matcher>.txt in "
                          "--workdir, named after the matches file); its log goes beside it."),
    ] = None,
    matcher: Annotated[str, typer.Option(help="Matcher name.")] = "sift-nn",
    topk: Annotated[
        int | None,
        typer.Option(help="Database images per query (default: 10, or the dataset protocol's)."),
    ] = None,
    weights: Weights = None,
    merge: Merge = "after",
    match_threshold: MatchThreshold = 0.5,
    bf16: Bf16 = False,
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
        typer.Option(help="Verification: fewest PnP inliers (default: 60 for dgcgnn, 4 for "
                          "sift-nn).")
    ] = None,
    min_coverage: Annotated[
        float | None,
        typer.Option(help="Verification: least fraction of an 8x8 image grid holding an "
                          "inlier (default: 0.2 for dgcgnn, 0 for sift-nn)."),
    ] = None,
    max_rival_ratio: Annotated[
        float | None,
        typer.Option(help="Verification: largest inlier ratio of the best other pose to this "
                          "one (default: 0.5 for dgcgnn, 1 for sift-nn)."),
    ] = None,
    units: Annotated[str, typer.Option(help="Units of the scene, for reports.")] = "scene units",
):
    """Estimate query poses (PnP-RANSAC + LM). With --images and --sfm: the whole run.

    With --dataset the PnP options default to the dataset protocol's and any given one
    overrides it.
    """
    # The PnP options default to None: an option not given keeps the preset's value.
    overrides = {"solver": solver, "method": method, "max_error_px": max_error_px,
                 "iterations": iterations, "confidence": confidence, "seed": seed}
    options = _matcher_options(matcher, weights, merge, match_threshold, bf16)
    verify_conf = _verify(matcher, verify, min_inliers, min_coverage, max_rival_ratio)
    if topk is not None:
        from .options import COUNT, check_number

        check_number("--topk", topk, COUNT)
    if dataset is not None:
        given = [name for name, value in (("--images", images), ("--sfm", sfm),
                                          ("--queries", queries), ("--holdout", holdout),
                                          ("--pairs", pairs_path), ("--gt", gt),
                                          ("--matches", matches)) if value]
        if given:
            raise DgclocError(f"--dataset takes its inputs from the dataset; {given[0]} "
                              "cannot be given with it")
        _localize_dataset(dataset, scene, root, route, workdir, matcher, options, topk,
                          overrides, verify_conf)
        return
    pnp = _pnp("default", overrides)
    if workdir is None:
        raise DgclocError("give --workdir")
    if matches is not None:
        given = [name for name, value in (("--images", images), ("--sfm", sfm),
                                          ("--holdout", holdout), ("--pairs", pairs_path))
                 if value]
        if given:
            raise DgclocError(f"{given[0]} is for the whole run; with --matches, give "
                              "--queries, --features, --map (and --gt)")
        _localize_stage(workdir, matches, queries, pnp, gt, units,
                        features or workdir / "features.h5", map_path or workdir / "map.h5",
                        output, verify_conf)
        return
    if output is not None:
        raise DgclocError("--output is for stage mode (--matches); a whole run writes into "
                          "--workdir")
    if images is None or sfm is None:
        raise DgclocError("a whole run needs --images and --sfm (or give --matches)")
    from .pipeline import RunConfig, run

    out = run(workdir, images, sfm, queries, holdout or [], pairs_path, gt,
              RunConfig(matcher=matcher, topk=topk or 10, pnp=pnp, units=units,
                        matcher_options=options, verify=verify_conf),
              console=console)
    n_ok = sum(r.success for r in out.results)
    console.print(f"localized {n_ok} of {_plural(len(out.results), 'query', 'queries')} "
                  f"→ {out.poses}")
    console.print(f"report: {out.report}")


def _verify(matcher: str, enabled: bool, min_inliers: int | None, min_coverage: float | None,
            max_rival_ratio: float | None):
    """The matcher's verification rule with the thresholds the user gave."""
    from dataclasses import replace

    from .verification import default_for

    given = {k: v for k, v in (("min_inliers", min_inliers), ("min_coverage", min_coverage),
                               ("max_rival_ratio", max_rival_ratio)) if v is not None}
    if given and not enabled:
        raise DgclocError("--min-inliers / --min-coverage / --max-rival-ratio are "
                          "verification thresholds; they cannot be given with --no-verify")
    return replace(default_for(matcher), enabled=enabled, **given)


def _pnp(preset: str, overrides: dict):
    """A PnP preset with the options the user gave; a pixel threshold replaces the preset's
    normalised one (the DGC-GNN protocol's)."""
    from dataclasses import replace

    from .localize import configure, confs

    conf = confs[preset]
    if overrides.get("max_error_px") is not None:
        conf = replace(conf, max_error_normalized=None, max_error_px=overrides["max_error_px"])
    return configure(conf, **overrides)


def _localize_dataset(dataset, scene, root, route, workdir, matcher, options, topk, overrides,
                      verify):
    """A benchmark scene (or all) with the dataset's protocol defaults."""
    from .datasets import DATASETS, PROTOCOLS, prepare_scene
    from .pipeline import RunConfig, run_scene, scene_from_dataset

    if dataset not in DATASETS:
        raise DgclocError(f"unknown dataset {dataset!r}; datasets: {', '.join(DATASETS)}")
    if scene is None or root is None:
        raise DgclocError("--dataset needs --scene and --root")
    scenes = DATASETS[dataset].evaluated_scenes if scene == "all" else [scene]
    protocol = PROTOCOLS.get((dataset, route))
    if protocol is None:
        raise DgclocError(f"{dataset} has no {route!r} route; routes: "
                          f"{', '.join(DATASETS[dataset].routes)}")
    _pnp(protocol.pnp, overrides)  # refuse bad options before any scene runs
    for name in scenes:
        base = workdir or Path("outputs") / dataset
        out = base if workdir is not None and len(scenes) == 1 else base / name
        inputs = prepare_scene(dataset, name, root, out, route)
        conf = RunConfig(matcher=matcher, matcher_options=options,
                         topk=topk if topk is not None else inputs.protocol.topk,
                         pnp=_pnp(inputs.protocol.pnp, overrides), units=inputs.units,
                         verify=verify)
        console.print(f"[bold]{dataset} / {name}[/] ({inputs.protocol.name}, route {route})")
        res = run_scene(scene_from_dataset(inputs), out, conf,
                        title=f"{dataset} {name} ({matcher}, {inputs.protocol.name})",
                        console=console)
        n_ok = sum(r.success for r in res.results)
        console.print(f"localized {n_ok} of {_plural(len(res.results), 'query', 'queries')} "
                      f"→ {res.poses}")


def _localize_stage(workdir, matches, queries, pnp, gt, units, feature_path, map_path, output,
                    verify):
    """PnP on a matches file. The poses are named after it (``matches-dgcgnn.h5`` →
    ``poses-dgcgnn.txt``, report in ``report-dgcgnn/``), so two matchers share a workdir."""
    from .evaluation import check_gt_coverage, evaluate_poses
    from .io.text import read_poses, read_query_list
    from .pipeline import localize_all, write_pose_outputs
    from .report import print_report, write_report

    if queries is None:
        raise DgclocError("give --queries with --matches")
    cams = read_query_list(queries)
    gt_poses = None
    if gt is not None:
        gt_poses = read_poses(gt)
        check_gt_coverage(cams, gt_poses, gt)
    tag = Path(matches).stem.removeprefix("matches-") or "matches"
    poses_path = output or workdir / f"poses-{tag}.txt"
    results, inputs = localize_all(feature_path, map_path, matches, cams, pnp, verify=verify)
    poses, log = write_pose_outputs(poses_path, results, pnp, cams, inputs, verify)
    n_ok = sum(r.success for r in results)
    console.print(f"localized {n_ok} of {_plural(len(results), 'query', 'queries')} → {poses} "
                  f"(log {log})")
    if gt_poses is not None:
        ev = evaluate_poses({r.name: r.cam_from_world for r in results}, gt_poses, list(cams),
                            gt_path=gt)
        folder = poses.parent / f"report-{poses.stem.removeprefix('poses-')}"
        paths = write_report(ev, folder, title="dgcloc localize", units=units)
        print_report(ev, title="dgcloc localize", units=units, console=console)
        console.print(f"report: {paths['md']}")


@app.command()
def report(
    output: Annotated[Path, typer.Option(help="Folder for report.json/.md/.png.")],
    poses: Annotated[
        Path | None, typer.Option(help="Estimated poses (hloc results format).")
    ] = None,
    gt: Annotated[Path | None, typer.Option(help="Ground-truth poses (hloc format).")] = None,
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
        Path | None, typer.Option(help="poses_log.json: report the summed PnP time.")
    ] = None,
):
    """Errors under both protocols (hloc and GoMatch/DGC-GNN), recall, tables and plots."""
    if run:
        from .options import NON_NEGATIVE_INT, check_number
        from .scenes_report import write_scenes_report

        check_number("--pictures", pictures, NON_NEGATIVE_INT)
        runs = {}
        for item in run:
            name, sep, path = item.partition("=")
            if not sep:
                raise DgclocError(f"--run takes NAME=WORKDIR, got {item!r}")
            runs[name] = Path(path)
        md = write_scenes_report(runs, output, title=title, reference=reference,
                                 pictures_per_scene=pictures)
        console.print(f"report: {md}")
        return
    if poses is None or gt is None:
        raise DgclocError("give --poses and --gt (one run) or --run NAME=WORKDIR (several)")
    from .evaluation import DEFAULT_THRESHOLDS, evaluate_poses
    from .io.text import read_poses
    from .report import print_report, write_report

    thresholds = DEFAULT_THRESHOLDS
    if threshold:
        try:
            thresholds = tuple(tuple(float(v) for v in s.split(",")) for s in threshold)
            if any(len(t) != 2 or not all(0 < v < math.inf for v in t) for t in thresholds):
                raise ValueError
        except ValueError:
            raise DgclocError("--threshold must be 'T,R' with positive numbers, like 0.25,2; "
                              f"got {' '.join(threshold)}") from None
    timings = None
    if log is not None:
        from .provenance import file_digest
        from .report import localize_time, read_pose_log

        pose_log = read_pose_log(log)
        if pose_log.get("poses_sha256") != file_digest(poses):
            raise DgclocError(f"this log belongs to other poses than {poses} (give the log "
                              "written beside them)", log)
        timings = {"localize": localize_time(pose_log)}
    ev = evaluate_poses(read_poses(poses), read_poses(gt), _names(queries), thresholds,
                        gt_path=gt)
    paths = write_report(ev, output, title=title, units=units, timings=timings)
    print_report(ev, title=title, units=units, console=console, timings=timings)
    console.print(f"report: {paths['md']}")


@app.command()
def demo(
    workdir: Workdir = Path("outputs/demo"),
    matcher: Annotated[
        list[str] | None,
        typer.Option(help="Matchers to compare (default: sift-nn and, with shipped weights, "
                          "dgcgnn)."),
    ] = None,
    topk: Annotated[int, typer.Option(help="Database images per query.")] = 10,
    weights: Weights = None,
):
    """Run everything on the bundled Sacré-Cœur photos, leave-one-out, and report."""
    from . import demo as demo_module
    from .options import COUNT, check_number

    check_number("--topk", topk, COUNT)
    options = {"dgcgnn": {"weights": weights}} if weights is not None else None
    if weights is not None and not matcher:
        matcher = ["sift-nn", "dgcgnn"]
    demo_module.main(workdir, matcher, topk, console=console, matcher_options=options)


data_app = typer.Typer(
    help="Benchmark datasets: check what is present; build a missing 7Scenes SfM model.",
    no_args_is_help=True,
)
app.add_typer(data_app, name="data")


@data_app.command("check")
def data_check(
    dataset: Annotated[str, typer.Option(help="7scenes | cambridge")],
    root: Annotated[Path, typer.Option(help="Dataset root.")],
    scene: Annotated[list[str] | None, typer.Option(help="Only these scenes. Repeatable.")] = None,
    route: Annotated[str, typer.Option(help="Route whose required files must be there.")] = "sfm",
):
    """List, per scene, the required files that are present or missing, and their sources."""
    from .datasets import DATASETS
    from .datasets.check import check_dataset, format_check, missing

    if dataset in DATASETS and route not in DATASETS[dataset].routes:
        raise DgclocError(f"{dataset} has no {route!r} route; routes: "
                          f"{', '.join(DATASETS[dataset].routes)}")
    statuses = check_dataset(dataset, root, scene)
    console.print(format_check(statuses), highlight=False, markup=False, soft_wrap=True)
    absent = missing(statuses, route)
    if absent:
        Console(stderr=True).print(
            f"error: {len(absent)} file(s) needed by the {route} route are missing under {root}",
            highlight=False, markup=False)
        raise typer.Exit(1)


@data_app.command("triangulate")
def data_triangulate(
    scene: Annotated[str, typer.Option(help="7Scenes scene (e.g. stairs).")],
    root: Annotated[Path, typer.Option(help="7Scenes root (holds <scene>/seq-XX).")],
    dataset: Annotated[str, typer.Option(help="Only 7scenes.")] = "7scenes",
    output: Annotated[
        Path | None,
        typer.Option(help="Model folder (default: <root>/7scenes_sfm_triangulated/<scene>/"
                          "triangulated, where the SfM route looks)."),
    ] = None,
):
    """Triangulate a 7Scenes SfM model from the dataset's poses, in Sattler's layout.

    For users without Sattler's 7scenes_sfm_triangulated download; the model is marked as
    dgcloc's (its numbers are not comparable to hloc's published ones).
    """
    from .datasets import sevenscenes

    if dataset != "7scenes":
        raise DgclocError(f"data triangulate supports 7scenes only, not {dataset!r} "
                          "(Cambridge ships its models)")
    console.print(f"triangulating {scene} (COLMAP SIFT, fixed poses)")
    out = sevenscenes.triangulate_scene(root, scene, output, progress=True)
    console.print((out / sevenscenes.TRIANGULATED_NOTE).read_text().strip(), highlight=False)
    console.print(f"model → {out}")


@app.command("train-data")
def train_data(
    kind: Annotated[str, typer.Argument(help="sfm | rgbd | synthetic")],
    output: Annotated[Path, typer.Option(help="Sample cache (.h5) to write or extend.")],
    n: Annotated[int | None, typer.Option("-n", help="Number of samples (all when None).")] = None,
    seed: Annotated[int, typer.Option(help="Seed (same seed, same samples).")] = 0,
    images: Annotated[
        list[Path] | None, typer.Option(help="sfm: image folder (reconstructed unless --sfm).")
    ] = None,
    sfm: Annotated[list[Path] | None, typer.Option(help="sfm: COLMAP model per --images.")] = None,
    megadepth: Annotated[Path | None, typer.Option(help="sfm: MegaDepth root.")] = None,
    scene: Annotated[list[str] | None, typer.Option(help="sfm: MegaDepth scene id.")] = None,
    rgbd: Annotated[list[Path] | None, typer.Option(help="rgbd: scene folder.")] = None,
    rgbd_format: Annotated[str, typer.Option(help="rgbd: 7scenes | scannet.")] = "7scenes",
    pairs: Annotated[Path | None, typer.Option(help="rgbd: pair file (query db).")] = None,
    textures: Annotated[
        list[Path] | None, typer.Option(help="synthetic: folders of photos used as textures.")
    ] = None,
    db_per_query: Annotated[int, typer.Option(help="Database images per query.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Start the cache afresh.")] = False,
    trust_pickle: Annotated[
        bool,
        typer.Option(help="sfm: allow MegaDepth's scene_info npz, which holds pickled Python "
                          "objects that can run code when loaded; only for files from a source "
                          "you trust (D2-Net's preprocessing)."),
    ] = False,
):
    """Build training samples (query keypoints vs. db 3D points with GT) into an h5 cache."""
    from .options import COUNT, NON_NEGATIVE_INT, check_number
    from .training.cache import main as cache_main

    if n is not None:
        check_number("-n", n, COUNT)
    check_number("--seed", seed, NON_NEGATIVE_INT)
    check_number("--db-per-query", db_per_query, COUNT)
    path = cache_main(kind, output, n, seed, overwrite, trust_pickle=trust_pickle,
                      images=images or (), sfm=sfm or (),
                      megadepth=megadepth, scenes=scene or (), rgbd=rgbd or (),
                      rgbd_format=rgbd_format, pairs=pairs, textures=textures or (),
                      db_per_query=db_per_query)
    console.print(f"samples: {path}")


@app.command()
def train(
    config: Annotated[Path, typer.Option(help="Training config (JSON; see docs/training.md).")],
    output: Annotated[Path | None, typer.Option(help="Run folder (overrides the config).")] = None,
    resume: Annotated[Path | None, typer.Option(help="Continue from this checkpoint.")] = None,
    max_steps: Annotated[int | None, typer.Option(help="Stop after this many steps.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (overrides the config).")] = None,
):
    """Train the DGC-GNN matcher (spec §3); also under `torchrun --nproc_per_node K`."""
    from .options import COUNT, check_number
    from .training.trainer import TrainConfig
    from .training.trainer import main as train_main

    if max_steps is not None:
        check_number("--max-steps", max_steps, COUNT)
    cfg = TrainConfig.from_file(config, output=str(output) if output else None,
                                max_steps=max_steps, seed=seed)
    summary = train_main(cfg, resume)
    console.print_json(data=summary)


@app.command("evaluate-matching")
def evaluate_matching(
    samples: Annotated[list[Path], typer.Option(help="Sample cache(s) from `dgcloc train-data`.")],
    output: Annotated[Path, typer.Option(help="Folder for matching.json/.md (+ sweep plot).")],
    weights: Annotated[
        list[Path] | None, typer.Option(help="DGC-GNN weights to evaluate. Repeatable.")
    ] = None,
    untrained: Annotated[bool, typer.Option(help="Add the untrained model (seed 0).")] = False,
    oracle: Annotated[bool, typer.Option(help="Add the Oracle (ground-truth matches).")] = True,
    sweep: Annotated[bool, typer.Option(help="Outlier-sensitivity sweep (ratios 1 … 0).")] = False,
    topk: Annotated[
        int,
        typer.Option("--k", help="db images per query: 1 = every sample alone; k > 1 merges a "
                                 "query's first k samples after matching (needs a cache built "
                                 "with --db-per-query k)."),
    ] = 1,
    bf16: Bf16 = False,
):
    """The 2D-3D matching benchmark: reprojection AUC@1/5/10 px, precision, pose quantiles."""
    import torch

    from . import evaluate_matching as em
    from .model import DGCGNN, load_matcher
    from .options import COUNT, check_number
    from .training.cache import read_samples

    check_number("--k", topk, COUNT)
    data = [s for path in samples for s in read_samples(path)]
    fns: dict[str, em.MatchFn] = {}
    if oracle:
        fns["Oracle"] = em.oracle
    for w in weights or []:
        fns[f"DGC-GNN ({w.stem})"] = em.dgcgnn(load_matcher(w), bf16)
    if untrained:
        torch.manual_seed(0)
        fns["DGC-GNN (untrained)"] = em.dgcgnn(DGCGNN().eval(), bf16)
    if not fns:
        raise DgclocError("nothing to evaluate: give --weights, --untrained or --oracle")
    if not data:
        raise DgclocError("the sample caches hold no samples", samples[0])
    groups = em.query_groups([s.name for s in data], topk)
    if topk > 1 and max(len(g) for g in groups) < 2:
        raise DgclocError(f"--k {topk}: every query has a single db image in these caches "
                          "(build them with `dgcloc train-data --db-per-query K`)")
    results = [em.evaluate(name, data, fn, groups=groups) for name, fn in fns.items()]
    sweep_results = em.outlier_sweep(data, fns, groups=groups) if sweep else None
    em.write_results(output, results, sweep_results)
    console.print(em.markdown_table(results), highlight=False, markup=False)
    console.print(f"results: {output / 'matching.md'}")


weights_app = typer.Typer(help="DGC-GNN weights: import the authors' checkpoint, export a "
                          "training checkpoint.",
                          no_args_is_help=True)
app.add_typer(weights_app, name="weights")


@weights_app.command("import")
def weights_import(
    src: Annotated[Path, typer.Argument(help="The authors' Lightning checkpoint (best.ckpt).")],
    dst: Annotated[Path, typer.Argument(help="dgcloc weights file to write.")],
):
    """Convert an authors' checkpoint without pytorch_lightning and without running its code."""
    from .model import import_authors_checkpoint

    cfg = import_authors_checkpoint(src, dst)
    console.print(f"weights: {dst} (att_layers {list(cfg.att_layers)}, colour {cfg.use_color})")


@weights_app.command("export")
def weights_export(
    src: Annotated[Path, typer.Argument(help="A dgcloc training checkpoint (RUN/last.ckpt).")],
    dst: Annotated[Path, typer.Argument(help="dgcloc weights file to write.")],
    half: Annotated[bool, typer.Option(help="Store weight matrices in float16 (as shipped).")]
    = False,
):
    """Turn a training checkpoint into a weights file for --weights."""
    from .training.trainer import export_weights

    step = export_weights(src, dst, half=half)
    console.print(f"weights: {dst} (step {step})")


@app.command()
def bench(
    output: Annotated[Path | None, typer.Option(help="Write the results as JSON.")] = None,
    sizes: Annotated[list[int] | None, typer.Option(help="N = M sizes. Repeatable.")] = None,
    runs: Annotated[int, typer.Option(help="Timed runs per setting (median).")] = 20,
    threads: Annotated[int, typer.Option(help="CPU threads.")] = 2,
):
    """Time each DGC-GNN stage at N = M points, float32 and bfloat16, with peak memory."""
    from .model import bench as bench_module
    from .options import COUNT, check_number

    check_number("--runs", runs, COUNT)
    check_number("--threads", threads, COUNT)
    for size in sizes or ():
        check_number("--sizes", size, COUNT)
    bench_module.main(output, sizes=tuple(sizes or (256, 512, 1024)), runs=runs, threads=threads)


benchmark_app = typer.Typer(help="Benchmarks on real captures.", no_args_is_help=True)
app.add_typer(benchmark_app, name="benchmark")


def _default_shared() -> Path:
    """``$DGCLOC_SHARED``, else the ``shared/`` folder beside a source checkout."""
    import os

    if os.environ.get("DGCLOC_SHARED"):
        return Path(os.environ["DGCLOC_SHARED"])
    return Path(__file__).resolve().parents[2] / "shared"


@benchmark_app.command("localization")
def benchmark_localization(
    output: Annotated[Path, typer.Option(help="Folder for records, tables and plots.")] = Path(
        "outputs/benchmark"),
    shared: Annotated[
        Path | None,
        typer.Option(help="The shared data folder (default: $DGCLOC_SHARED, else ../shared "
                          "beside the checkout)."),
    ] = None,
    scene: Annotated[
        list[str] | None, typer.Option(help="Only these scenes (see docs). Repeatable.")
    ] = None,
    split: Annotated[str, typer.Option(help="validation | evaluation | all.")] = "all",
    matcher: Annotated[
        list[str] | None, typer.Option(help="Matchers (default: sift-nn and dgcgnn).")
    ] = None,
    solver: Annotated[
        list[str] | None, typer.Option(help="PnP solvers (default: opencv and pycolmap).")
    ] = None,
    folds: Annotated[
        int, typer.Option(help="Folds of every-5th hold-outs: 5 = every image a query once, "
                               "1 = the single split.")
    ] = 5,
    weights: Weights = None,
):
    """Localize held-out photos of real captures against maps re-triangulated without them."""
    from . import benchmark

    options = {"dgcgnn": {"weights": weights}} if weights is not None else None
    md = benchmark.main(shared or _default_shared(), output, scene or (), split,
                        matcher or ("sift-nn", "dgcgnn"), solver or ("opencv", "pycolmap"),
                        options, folds, console=console)
    console.print(f"benchmark: {md}")


@app.command("matchers")
def list_matchers():
    """List the available matchers."""
    from . import matchers

    for name in matchers.available():
        console.print(name)


class Interrupted(BaseException):
    """Ctrl-C, raised instead of KeyboardInterrupt, which typer turns into a silent exit."""


def _interrupt(signum, frame) -> None:
    raise Interrupted


class _WarningHandler(logging.Handler):
    """dgcloc's warnings as ``warning: …`` lines on stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        Console(stderr=True).print(f"[yellow]warning:[/] {escape(record.getMessage())}",
                                   highlight=False, soft_wrap=True, markup=True)


def _help_command() -> str:
    """``dgcloc [group] [command] --help`` for the command line being run."""
    words = ["dgcloc"]
    known = {c.name or c.callback.__name__.rstrip("_") for c in app.registered_commands}
    groups = {g.name: g.typer_instance for g in app.registered_groups}
    args = sys.argv[1:]
    if args and args[0] in groups:
        sub = {c.name or c.callback.__name__ for c in groups[args[0]].registered_commands}
        words += [args[0]] + ([args[1]] if len(args) > 1 and args[1] in sub else [])
    elif args and args[0] in known:
        words.append(args[0])
    return " ".join([*words, "--help"])


def main() -> None:
    """Console entry point: user errors become one line on stderr and exit code 1; Ctrl-C is
    one line and exit code 130 (every output is written atomically, so nothing is half done)."""
    from .log import logger

    logger.addHandler(_WarningHandler())
    logger.propagate = False
    signal.signal(signal.SIGINT, _interrupt)
    try:
        code = app(standalone_mode=False)  # a command's typer.Exit comes back as its code
        if isinstance(code, int) and code:
            sys.exit(code)
    except typer.TyperException as err:  # a usage error: unknown option, unparsable value
        message = err.format_message() if hasattr(err, "format_message") else str(err)
        if message:  # (no message: the help was shown because no arguments were given)
            Console(stderr=True).print(
                f"[bold red]error:[/] {escape(message)} (see `{_help_command()}`)",
                highlight=False, soft_wrap=True)
        sys.exit(getattr(err, "exit_code", 2))
    except (Interrupted, KeyboardInterrupt):
        Console(stderr=True).print("interrupted: finished outputs are kept, the unfinished "
                                   "one was not written", highlight=False, soft_wrap=True)
        sys.exit(130)
    except DgclocError as err:
        Console(stderr=True).print(f"[bold red]error:[/] {escape(str(err))}", highlight=False,
                                   soft_wrap=True,
                                   markup=True)
        sys.exit(1)
    except OSError as err:
        where = f"{err.filename}: " if err.filename else ""
        Console(stderr=True).print(f"[bold red]error:[/] {where}{err.strerror or err}",
                                   highlight=False, soft_wrap=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
