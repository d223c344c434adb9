"""``dgcloc demo``: the whole pipeline on two real cases, side by side.

1. **The hard case**, always: the bundled Sacré-Cœur photos, leave-one-out. A reference model is
   reconstructed from all ten tourist photos (its poses are the ground truth); each photo is
   then localized against a map built without it (its observations removed, points left with
   fewer than two observations dropped). Wide baselines: the shipped DGC-GNN fails here.
2. **A capture where DGC-GNN localizes**, when the ``shared/`` data folder is there: the
   benchmark's ``viking`` scene (49 photos of a painted figurine, a dense ring of views,
   Apache-2.0), fold 0, built and scored exactly as ``dgcloc benchmark localization`` does
   (docs/localization_benchmark.md). It is a *validation* scene of that benchmark, where the
   verification rules were tuned, and it says so.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track

from . import benchmark, layout, matchers
from . import match as match_stage
from .benchmark_records import THRESHOLDS as BENCHMARK_THRESHOLDS
from .benchmark_records import summarize
from .benchmark_scenes import SCENES, select_scenes
from .evaluation import RecallThreshold, evaluate_poses
from .geometry import Camera, Rigid3d
from .io.atomic import write_text_atomic
from .io.colmap import holdout_queries, read_model
from .io.features import read_features_many
from .localize import localize_query, write_pose_outputs
from .pipeline import RunConfig, StageFiles, prepare_stages, run_facts
from .pnp import PnPConfig, PoseResult
from .provenance import Provenance
from .report import comparison_table, print_report, write_report
from .scene import scene_of_model
from .sfm import reconstruct
from .verification import default_for

DEMO_IMAGES = Path(__file__).parent / "data" / "sacre_coeur"
# Both cases in one unit: the camera-centre error as a percentage of the scene depth (the
# median camera-to-point distance of the reference model), with the benchmark's thresholds.
UNITS = "% of depth"
THRESHOLDS = tuple(RecallThreshold(100 * t, r) for t, r in BENCHMARK_THRESHOLDS)
CAPTURE_SCENE = "viking"  # a benchmark scene where the shipped DGC-GNN localizes
CAPTURE_FOLD = 0


def in_percent_of_depth(poses: Mapping[str, Rigid3d | None],
                        depth: float) -> dict[str, Rigid3d | None]:
    """The poses in a world scaled so that the scene depth is 100: their camera-centre errors
    read as percentages of the depth, their rotation errors unchanged."""
    return {name: None if p is None else Rigid3d(p.rotation, p.translation * 100.0 / depth)
            for name, p in poses.items()}


def default_matchers() -> list[str]:
    """The SIFT baseline, with DGC-GNN beside it when its weights ship (docs/model_card.md)."""
    return ["sift-nn", "dgcgnn"] if layout.DEFAULT_WEIGHTS.exists() else ["sift-nn"]


def main(
    workdir: Path = Path("outputs/demo"),
    matchers_to_run: Sequence[str] | None = None,
    topk: int = layout.TOPK,
    progress: bool = True,
    console: Console | None = None,
    matcher_options: Mapping[str, Mapping] | None = None,
    shared: Path | None = None,
) -> dict[str, Path]:
    """Run the demo: the Sacré-Cœur case, then (with ``shared``, the shared data folder) the
    capture case. ``matcher_options`` maps a matcher name to its options (e.g. weights)."""
    console = console or Console()
    matchers_to_run = list(matchers_to_run or default_matchers())
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    console.print("[bold]Case 1: Sacré-Cœur, the hard case[/] (bundled tourist photos, "
                  "leave-one-out)")
    outputs, summary = sacre_coeur(workdir, matchers_to_run, topk, progress, console,
                                   matcher_options)
    console.print(f"\n[bold]Case 2: {CAPTURE_SCENE}, a capture where DGC-GNN localizes[/]")
    capture = capture_case(shared, workdir / CAPTURE_SCENE, matchers_to_run, progress, console,
                           matcher_options)
    if capture is not None:
        summary[CAPTURE_SCENE] = capture
        outputs[CAPTURE_SCENE] = workdir / CAPTURE_SCENE
    write_text_atomic(workdir / "demo_summary.json", json.dumps(summary, indent=2))
    console.print(f"[bold green]outputs[/] in {workdir.resolve()}:")
    for key, path in outputs.items():
        console.print(f"  {key:20s} {path}")
    return outputs


def sacre_coeur(
    workdir: Path,
    matchers_to_run: Sequence[str],
    topk: int,
    progress: bool,
    console: Console,
    matcher_options: Mapping[str, Mapping] | None,
) -> tuple[dict[str, Path], dict]:
    """Case 1: every bundled photo localized against a map without it; the outputs and a
    summary per matcher."""
    timings: dict[str, float] = {}

    t = time.perf_counter()
    console.print("[bold]1/5[/] reference SfM model of the bundled photos (pycolmap)")
    model_dir = reconstruct(DEMO_IMAGES, workdir / "sfm")
    timings["reference_sfm"] = time.perf_counter() - t

    console.print("[bold]2-4/5[/] SIFT keypoints + colours, the descriptor-free map, "
                  "retrieval (VLAD on RootSIFT)")
    model = read_model(model_dir)
    cameras, gt = holdout_queries(
        model_dir, sorted(im.name for im in model.images.values() if im.has_pose), model)
    # Every photo is a query against the map without it (below); the stages are the run's.
    stage = prepare_stages(scene_of_model(DEMO_IMAGES, model_dir, cameras, gt, (), model,
                                          progress=False),
                           workdir, topk=topk, progress=progress, timings=timings)
    depth = benchmark.scene_depth(model_dir)
    outputs: dict[str, Path] = {}
    evaluations, refused = {}, {}
    for rank, matcher_name in enumerate(matchers_to_run):
        matcher = matchers.create(matcher_name, **(matcher_options or {}).get(matcher_name, {}))
        # The first matcher's files go to the work directory itself (poses.txt, report.json),
        # the others' to a folder each.
        sub = workdir if rank == 0 else workdir / matcher_name
        sub.mkdir(parents=True, exist_ok=True)
        results, poses_path, stage_times = leave_one_out(stage, matcher, cameras, topk, sub,
                                                         progress)
        stage_times = {**timings, **stage_times}
        names = stage.smap.image_names
        evaluation = evaluate_poses(
            in_percent_of_depth({r.name: r.cam_from_world for r in results}, depth),
            in_percent_of_depth(gt, depth), names, THRESHOLDS)
        evaluations[matcher_name] = evaluation
        refused[matcher_name] = sum(r.rejected_pose is not None for r in results)
        extra = run_facts(stage.smap, workdir / layout.MAP, results,
                          RunConfig(matcher_name, topk=topk))
        extra["protocol"] = "leave-one-out on the bundled Sacré-Cœur photos"
        extra["scene_depth"] = depth
        extra["median_center_error_relative"] = evaluation.hloc.median_translation / 100.0
        title = f"dgcloc demo: Sacré-Cœur leave-one-out ({matcher_name})"
        paths = write_report(evaluation, sub, title=title, units=UNITS, timings=stage_times,
                             extra=extra)
        print_report(evaluation, title=title, units=UNITS, console=console, timings=stage_times)
        console.print(f"errors in % of the scene depth ({depth:.3g} SfM units, the median "
                      "camera-to-point distance of the reference model)")
        outputs.update({f"{matcher_name}:{k}": v for k, v in paths.items()})
        outputs[f"{matcher_name}:poses"] = poses_path
    if len(evaluations) > 1:
        outputs["comparison"] = side_by_side(evaluations, refused, workdir, console)
    summary = {k: {"n_localized": e.hloc.n_localized, "n_queries": e.hloc.n_queries,
                   "n_refused": refused[k],
                   "median_center_error_pct_of_depth": e.hloc.median_translation,
                   "median_rotation_deg": e.hloc.median_rotation_deg}
               for k, e in evaluations.items()}
    return outputs, summary


def leave_one_out(stage: StageFiles, matcher, cameras: Mapping[str, Camera], topk: int,
                  out: Path, progress: bool) -> tuple[list[PoseResult], Path, dict[str, float]]:
    """Each photo of the map matched and localized against the map without it: its matches
    file (recording the leave-one-out), poses and log in ``out``, and the stages' seconds."""
    full_map, names = stage.smap, stage.smap.image_names
    feats = read_features_many(stage.features, names)
    pnp, verify = PnPConfig(), default_for(matcher.name)
    lists = match_stage.topk_lists(stage.retrieval, names, full_map, topk)
    base = match_stage.provenance(stage.features_prov, full_map, lists, matcher, topk, cameras)
    prov = Provenance.create("match", {**base.settings, "leave_one_out": True}, base.inputs)
    times = {"match": 0.0, "localize": 0.0}
    results: list[PoseResult] = []

    def matched():
        for name in track(names, description=f"5/5 {matcher.name}", disable=not progress):
            t = time.perf_counter()
            loo_map = full_map.without_images([name])
            m = match_stage.match_query(matcher, name, feats[name], cameras[name], loo_map,
                                        lists[name], feats)
            times["match"] += time.perf_counter() - t
            t = time.perf_counter()
            results.append(localize_query(name, m, feats[name], cameras[name], loo_map, pnp,
                                          verify))
            times["localize"] += time.perf_counter() - t
            yield name, m

    match_stage.write_matches(out / layout.matches(matcher.name), prov, matched())
    poses_path, _ = write_pose_outputs(
        out / layout.POSES, results, pnp, cameras,
        {"features": stage.features_prov.fingerprint, "map": full_map.provenance.fingerprint,
         "matches": prov.fingerprint}, verify)
    return results, poses_path, times


def side_by_side(evaluations: Mapping, refused: Mapping[str, int], workdir: Path,
                 console: Console) -> Path:
    """The matchers of case 1 compared: ``comparison.md`` and the console lines."""
    table = comparison_table(evaluations, UNITS)
    path = workdir / "comparison.md"
    write_text_atomic(path, f"# Sacré-Cœur leave-one-out\n\n{table}")
    console.print("\n[bold]side by side[/] (hloc protocol: the camera-centre error; a "
                  "query that is not localized counts as failed)")
    for name, ev in evaluations.items():
        median = ("failed" if not np.isfinite(ev.hloc.median_translation) else
                  f"{ev.hloc.median_translation:.2g} {UNITS} / "
                  f"{ev.hloc.median_rotation_deg:.2g}°")
        console.print(
            f"  {name:10s} localized {ev.hloc.n_localized}/{ev.hloc.n_queries} "
            f"({refused[name]} weak poses refused by verification), median {median}, "
            f"within {ev.thresholds[0].label(UNITS)}: "
            f"{100 * ev.hloc.recall[ev.thresholds[0]]:.0f} %")
    console.print(
        "  These ten tourist photos are the hard, wide-baseline case: the shipped DGC-GNN "
        "does not localize them, and verification refuses its wrong poses instead of "
        "reporting them. Case 2 shows a capture where it does.")
    return path


def capture_case(
    shared: Path | None,
    workdir: Path,
    matchers_to_run: Sequence[str],
    progress: bool,
    console: Console,
    matcher_options: Mapping[str, Mapping] | None,
) -> dict | None:
    """Case 2: fold 0 of the benchmark's :data:`CAPTURE_SCENE`, run and scored as the
    benchmark does (OpenCV solver, each matcher's default verification); None, with a note,
    when the shared data folder is not there."""
    scene = select_scenes([CAPTURE_SCENE])[0]
    if shared is None or not scene.images(shared).is_dir():
        where = "no shared data folder given" if shared is None else f"{shared} has no {scene.path}"
        console.print(f"  skipped: {where}. With the project's shared/ folder beside the checkout "
                      "(or --shared DIR), the demo also runs this case.")
        return None
    console.print(f"  {scene.kind} ({scene.licence}); every 5th photo is a query against a map "
                  "re-triangulated without it. This is a [bold]validation[/] scene of the "
                  "benchmark: the verification rule was tuned on it.")
    fold = benchmark.prepare(scene, shared, workdir / "scene", CAPTURE_FOLD, progress)
    runs = benchmark.run_fold(fold, workdir / "run", matchers_to_run, ["opencv"],
                              dict(matcher_options or {}), progress)
    summary = {}
    for run in runs:
        s = summarize(run, default_for(run.matcher))
        summary[run.matcher] = s
        console.print(
            f"  {run.matcher:10s} accepted {s['accepted']}/{s['queries']} poses, "
            f"{s['wrong_accepted']} of them wrong; within (1 % of depth, 2°): "
            f"{100 * s['recall@0.01,2']:.0f} %, within (5 %, 10°): "
            f"{100 * s['recall@0.05,10']:.0f} %; median camera-centre error "
            + (f"{100 * s['median_translation_rel']:.2f} % of the scene depth "
               f"({fold.depth:.3g} units)" if np.isfinite(s["median_translation_rel"])
               else "∞ (half the queries or more not localized)"))
    console.print(f"  The whole benchmark ({len(SCENES)} scenes, both solvers): "
                  "docs/localization_benchmark.md")
    return summary
