"""``dgcloc localize``: three modes, each one library call.

* a benchmark scene (``--scene``, ``--dataset``): :func:`dgcloc.pipeline.run_dataset`;
* the whole run on a user's scene (``--images`` and ``--sfm``): :func:`dgcloc.pipeline.run`;
* stage mode, PnP on a matches file: :func:`dgcloc.pipeline.localize_matches`, verified by
  the rule of the matcher that the file records.

Each mode refuses, in one line, the options given that it does not use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .. import layout
from ..adapt import ADAPT_FROM_DB_IMAGES, DEFAULT_MINUTES
from ..errors import DgclocError
from ..verification import DEFAULTS as VERIFY_DEFAULTS
from . import common
from .common import check_count, console, in_workdir, matcher_options, refuse_unused


def _rule_defaults(field: str) -> str:
    """``25 for sift-nn, 200 for dgcgnn``: a verification field's per-matcher defaults, read
    from verification.DEFAULTS so the help cannot drift from the rule."""
    def shown(value) -> str:
        return "off" if value is None else f"{value:g}"

    return ", ".join(f"{shown(getattr(rule, field))} for {name}"
                     for name, rule in VERIFY_DEFAULTS.items())


# --help groups the options by what uses them: each mode's own inputs, then what they share.
WHOLE_RUN = "Whole run on your scene (--images, --sfm)"
DATASET = "Benchmark scene (--scene, --dataset)"
STAGE = "Stage mode: PnP on a matches file (--workdir, --matches)"
MATCHING = "Matching (whole run and benchmark scene)"
PNP = "PnP (every mode)"
VERIFICATION = "Verification (every mode)"
CLUSTER = "Scale-out (whole run and benchmark scene)"


def _opt(kind, help_text: str, *flags: str, panel: str | None = None):
    return Annotated[kind, typer.Option(*flags, help=help_text, rich_help_panel=panel)]


Weights = common.in_panel(common.Weights, MATCHING)
Merge = common.in_panel(common.Merge, MATCHING)
MatchThreshold = common.in_panel(common.MatchThreshold, MATCHING)
Bf16 = common.in_panel(common.Bf16, MATCHING)
MaxQueryKeypoints = common.in_panel(common.MaxQueryKeypoints, MATCHING)
MaxDbImages = common.in_panel(common.MaxDbImages, MATCHING)
MatcherOption = common.in_panel(common.MatcherOption, MATCHING)
Workers = common.in_panel(common.Workers, CLUSTER)
Scheduler = common.in_panel(common.Scheduler, CLUSTER)


Workdir = _opt(Path | None, "Folder for outputs; default place of every file (default with "
               "--scene: outputs/<dataset>/<scene>). Given alone, its newest matches-*.h5 is "
               "localized.")
Dataset = _opt(str | None, "Benchmark dataset: 7scenes | cambridge (default: the one with "
               "--scene).", panel=DATASET)
SceneName = _opt(str | None, "Benchmark scene (e.g. chess, KingsCollege), or 'all' of --dataset.",
                 panel=DATASET)
Root = _opt(Path | None, "Dataset root (see docs/datasets.md; default: $DGCLOC_DATA/<dataset>, "
            "else datasets/<dataset>).", panel=DATASET)
Route = _opt(str, "7Scenes: 'sfm' (Sattler's model) or 'depth' (GoMatch's).", panel=DATASET)
Images = _opt(Path | None, "Image root (whole run).", panel=WHOLE_RUN)
Sfm = _opt(Path | None, "COLMAP model (whole run).", panel=WHOLE_RUN)
Queries = _opt(Path | None, "Query list with intrinsics (stage mode default: the cameras the "
               "matches file was made with).", panel=STAGE)
Holdout = _opt(list[str] | None, "Hold this model image out as a query. Repeatable.",
               panel=WHOLE_RUN)
Pairs = _opt(Path | None, "Given pair file.", "--pairs", panel=WHOLE_RUN)
Gt = _opt(Path | None, "Ground-truth poses (hloc format).")
Matches = _opt(Path | None, "Stage mode: only run PnP on this matches file (default: the newest "
               "matches-*.h5 in --workdir).", panel=STAGE)
Features = _opt(Path | None, "features.h5 (stage mode; default: in --workdir).", panel=STAGE)
MapPath = _opt(Path | None, "map.h5 (stage mode; default: in --workdir).", "--map", panel=STAGE)
Output = _opt(Path | None, "Stage mode: poses file to write (default: poses-<matcher>.txt in "
              "--workdir, named after the matches file); its log goes beside it.", "--output",
              panel=STAGE)
MatcherName = _opt(str, "Matcher name (see `dgcloc matchers`).", panel=MATCHING)
Topk = _opt(int | None, "Database images per query (default: 10, or the dataset protocol's).",
            panel=MATCHING)
Solver = _opt(str | None, "opencv | pycolmap (default: opencv).", panel=PNP)
Method = _opt(str | None, "ap3p | p3p (opencv) (default: ap3p).", panel=PNP)
MaxErrorPx = _opt(float | None, "RANSAC threshold in pixels, divided by the focal length "
                  "(default: 12).", panel=PNP)
Iterations = _opt(int | None, "RANSAC iterations (default: 10000).", panel=PNP)
Confidence = _opt(float | None, "RANSAC confidence, in (0, 1) (default: 0.9999).", panel=PNP)
Seed = _opt(int | None, "RANSAC seed (default: 0).", panel=PNP)
Verify = _opt(bool, "Reject poses with weak support (docs/localization_benchmark.md); "
              "--no-verify writes every estimated pose, hloc-style.", panel=VERIFICATION)
MinInliers = _opt(int | None, "Verification: fewest PnP inliers "
                  f"(default: {_rule_defaults('min_inliers')}).", panel=VERIFICATION)
MinCoverage = _opt(float | None, "Verification: least fraction of an 8x8 image grid holding an "
                   f"inlier (default: {_rule_defaults('min_coverage')}).", panel=VERIFICATION)
MaxRivalRatio = _opt(float | None, "Verification: largest inlier ratio of the best other pose "
                     f"to this one (default: {_rule_defaults('max_rival_ratio')}).",
                     panel=VERIFICATION)
MaxSolverApart = _opt(float | None, "Verification: largest distance between this pose's camera "
                      "and the other PnP solver's on the same matches, as a fraction of the "
                      f"inlier depth (default: {_rule_defaults('max_solver_apart')}).",
                      panel=VERIFICATION)
Units = _opt(str, "Units of the scene, for reports.")
Adapt = _opt(bool | None, "dgcgnn, whole run: adapt the weights to the map's database images "
             "first (`dgcloc adapt`, once per map, cached in --workdir); default: when the map "
             f"has at least {ADAPT_FROM_DB_IMAGES} database images and no --weights are given "
             "(docs/localization_benchmark.md, \"Scene adaptation: where it pays\").",
             "--adapt/--no-adapt", panel=MATCHING)
AdaptMinutes = _opt(float | None, "dgcgnn, whole run: the adaptation's budget in minutes "
                    f"(default: {DEFAULT_MINUTES:g}); given, the run adapts.", panel=MATCHING)
DetectorName = _opt(str | None, "Whole run or --dataset/--scene: sift | xfeat "
                    "(dgcloc\\[learned]); default: the matcher's (xfeat for lighterglue and "
                    "xfeat-nn), else sift.", panel=MATCHING)

# What stage mode (PnP on a matches file) reads; any other option given is refused.
STAGE_MODE_OPTIONS = frozenset({
    "workdir", "queries", "gt", "matches", "features", "map_path", "output_path", "solver",
    "method", "max_error_px", "iterations", "confidence", "seed", "verify", "min_inliers",
    "min_coverage", "max_rival_ratio", "max_solver_apart", "units"})
# What a benchmark scene reads: its inputs come from the dataset.
DATASET_MODE_OPTIONS = frozenset({
    "workdir", "dataset", "scene", "root", "route", "matcher", "topk", "weights", "merge",
    "match_threshold", "bf16", "max_query_keypoints", "max_db_images", "matcher_option",
    "solver", "method", "max_error_px", "iterations", "confidence", "seed", "verify",
    "min_inliers", "min_coverage", "max_rival_ratio", "max_solver_apart", "detector",
    "workers", "scheduler"})
# Whole run: everything but the stage-mode inputs and the benchmark's.
WHOLE_RUN_OPTIONS = (frozenset(DATASET_MODE_OPTIONS | STAGE_MODE_OPTIONS | {
    "images", "sfm", "holdout", "pairs_path", "adapt", "adapt_minutes"})
    - {"dataset", "scene", "root", "route", "matches", "features", "map_path", "output_path"})
PNP_OPTIONS = ("solver", "method", "max_error_px", "iterations", "confidence", "seed")
RULE_THRESHOLDS = ("min_inliers", "min_coverage", "max_rival_ratio", "max_solver_apart")


def localize(
    ctx: typer.Context,
    workdir: Workdir = None,
    images: Images = None,
    sfm: Sfm = None,
    holdout: Holdout = None,
    pairs_path: Pairs = None,
    dataset: Dataset = None,
    scene: SceneName = None,
    root: Root = None,
    route: Route = "sfm",
    queries: Queries = None,
    gt: Gt = None,
    matches: Matches = None,
    features: Features = None,
    map_path: MapPath = None,
    output_path: Output = None,
    matcher: MatcherName = "sift-nn",
    topk: Topk = None,
    weights: Weights = None,
    merge: Merge = None,
    match_threshold: MatchThreshold = None,
    bf16: Bf16 = None,
    max_query_keypoints: MaxQueryKeypoints = None,
    max_db_images: MaxDbImages = None,
    matcher_option: MatcherOption = None,
    solver: Solver = None,
    method: Method = None,
    max_error_px: MaxErrorPx = None,
    iterations: Iterations = None,
    confidence: Confidence = None,
    seed: Seed = None,
    verify: Verify = True,
    min_inliers: MinInliers = None,
    min_coverage: MinCoverage = None,
    max_rival_ratio: MaxRivalRatio = None,
    max_solver_apart: MaxSolverApart = None,
    units: Units = "scene units",
    adapt: Adapt = None,
    adapt_minutes: AdaptMinutes = None,
    detector: DetectorName = None,
    workers: Workers = None,
    scheduler: Scheduler = None,
):
    """Estimate query poses (PnP-RANSAC + LM). With --images and --sfm: the whole run.

    With --scene, a benchmark scene: the dataset, its root and the output folder have
    defaults, and the PnP options default to the dataset protocol's (any given one
    overrides it). Otherwise PnP on a matches file (stage mode; with --workdir alone, its
    newest one).
    """
    check_count("--topk", topk)
    thresholds = _thresholds(ctx.params)
    if dataset is not None or scene is not None:
        _benchmark_scene(ctx, thresholds)
    elif matches is not None or not (images or sfm or holdout or pairs_path or detector):
        _stage_mode(ctx, thresholds)
    else:
        _whole_run(ctx, thresholds)


def _thresholds(params: dict) -> dict:
    """The verification thresholds given (refused with --no-verify, which has none)."""
    thresholds = {k: params[k] for k in RULE_THRESHOLDS if params[k] is not None}
    if thresholds and not params["verify"]:
        raise DgclocError("--min-inliers / --min-coverage / --max-rival-ratio / "
                          "--max-solver-apart are verification thresholds; they cannot be given "
                          "with --no-verify")
    return thresholds


def _pnp_overrides(params: dict) -> dict:
    """The PnP options given; those not given (None) keep the preset's values."""
    return {k: params[k] for k in PNP_OPTIONS}


def _rule(params: dict, thresholds: dict, adapted: bool):
    """The named matcher's rule on the run's keypoints, with the thresholds given."""
    from dataclasses import replace

    from .. import matchers
    from ..verification import default_for

    keypoints = params["detector"] or matchers.native_detector(params["matcher"])
    return replace(default_for(params["matcher"], adapted, keypoints),
                   enabled=params["verify"], **thresholds)


def _benchmark_scene(ctx: typer.Context, thresholds: dict) -> None:
    from ..pipeline import run_dataset
    from ..pnp import localized

    p = ctx.params
    refuse_unused(ctx, DATASET_MODE_OPTIONS, "a benchmark scene (--dataset/--scene: its "
                                             "inputs come from the dataset)")
    if p["scene"] is None:
        raise DgclocError("--dataset needs --scene")
    options = matcher_options(p["matcher"], p)
    for res in run_dataset(p["dataset"], p["scene"], p["root"], p["route"], p["workdir"],
                           matcher=p["matcher"], matcher_options=options, topk=p["topk"],
                           pnp_overrides=_pnp_overrides(p),
                           verify=_rule(p, thresholds, adapted=_adapted(p["weights"])),
                           detector=p["detector"], console=console,
                           cluster=common.cluster_config(p["workers"], p["scheduler"])):
        console.print(f"{localized(res.results)} → {res.poses}")


def _stage_mode(ctx: typer.Context, thresholds: dict) -> None:
    from ..pipeline import localize_matches
    from ..pnp import configure
    from ..report import print_report

    p = ctx.params
    refuse_unused(ctx, STAGE_MODE_OPTIONS, "stage mode (PnP on a matches file, which records "
                                           "its matcher and keypoints)")
    workdir, matches = p["workdir"], p["matches"]
    if matches is None:
        if workdir is None:
            raise DgclocError("give --workdir (or --matches; or --images and --sfm for a "
                              "whole run)")
        matches = layout.newest(workdir, layout.MATCHES_GLOB)
        if matches is None:
            raise DgclocError(f"{workdir} has no {layout.MATCHES_GLOB}: give --matches, or "
                              "--images and --sfm for a whole run")
    out, report = localize_matches(
        matches, in_workdir(p["features"], workdir, layout.FEATURES, "--features"),
        in_workdir(p["map_path"], workdir, layout.MAP, "--map"),
        p["output_path"] or layout.poses_for_matches(matches, workdir or matches.parent),
        p["queries"], configure("default", _pnp_overrides(p)), thresholds, p["verify"], p["gt"],
        p["units"], console=console)
    if out.evaluation is not None:
        print_report(out.evaluation, title="dgcloc localize", units=p["units"], console=console)
        console.print(f"report: {report['md']}")


def _whole_run(ctx: typer.Context, thresholds: dict) -> None:
    from ..pipeline import RunConfig, run
    from ..pnp import configure, localized

    p = ctx.params
    refuse_unused(ctx, WHOLE_RUN_OPTIONS, "a whole run (--images and --sfm)")
    if p["workdir"] is None:
        raise DgclocError("give --workdir")
    if p["images"] is None or p["sfm"] is None:
        raise DgclocError("a whole run needs --images and --sfm (or give --matches)")
    conf = RunConfig(matcher=p["matcher"], topk=p["topk"] or layout.TOPK,
                     pnp=configure("default", _pnp_overrides(p)), units=p["units"],
                     matcher_options=matcher_options(p["matcher"], p),
                     verify_changes={"enabled": p["verify"], **thresholds}, adapt=p["adapt"],
                     adapt_minutes=p["adapt_minutes"], detector=p["detector"])
    out = run(p["workdir"], p["images"], p["sfm"], p["queries"], p["holdout"] or [],
              p["pairs_path"], p["gt"], conf, console=console,
              cluster=common.cluster_config(p["workers"], p["scheduler"]))
    console.print(f"{localized(out.results)} → {out.poses}")
    console.print(f"report: {out.report}")


def _adapted(weights: Path | None) -> bool:
    """Whether --weights were adapted to a map (their poses verify with their own rule)."""
    if weights is not None and weights.is_file():
        from ..model import read_adaptation

        return read_adaptation(weights) is not None
    return False
