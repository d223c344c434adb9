"""The localization benchmark of real captures (``dgcloc benchmark localization``).

Every scene is a real photo set from ``shared/`` that the shipped DGC-GNN was not trained on.
Per scene:

1. a reference model: pycolmap SfM of all photos (7Scenes: the dataset's poses, triangulated);
2. every 5th registered image (sorted by name) is held out as a query, its reference pose is the
   ground truth; fold ``f`` holds out images ``f, f+5, …``, and the default five folds make
   every registered image a query once (``--folds 1`` is the single split);
3. the map's model is **re-triangulated** from the reference poses of the other images only
   (COLMAP SIFT on them, poses fixed), so a held-out image contributes no point;
4. the scene depth = the median camera-to-point distance over the map's observations; errors
   and thresholds are relative to it: recall at (1 % of depth, 2°) and (5 %, 10°).

Each matcher × solver run localizes every query with verification *recorded but not applied*,
so any acceptance rule can be scored afterwards (:func:`summarize`): recall, median errors, the
**precision of accepted poses** (the fraction of accepted poses within (5 %, 10°)) and the time
per query. Scenes are split into ``validation`` (every choice is tuned there) and ``evaluation``
(only reported).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
from rich.console import Console

from . import features as extract_stage
from . import layout, matchers, scene_map
from . import match as match_stage
from .adapt import AdaptConfig
from .benchmark_records import (
    QueryRecord,
    RunRecord,
    merge_folds,
    save_records,
)
from .benchmark_report import write_report
from .benchmark_scenes import Capture, select_scenes
from .distributed import ClusterConfig
from .errors import DgclocError
from .evaluation import pose_error
from .geometry import Rigid3d, camera_center
from .io.atomic import write_text_atomic
from .io.colmap import holdout_queries, read_model
from .io.features import features_provenance
from .io.text import write_poses
from .localize import localize_all
from .log import logger
from .options import POSITIVE, Bounds, check_number
from .pipeline import StageFiles, matches_fresh, prepare_stages
from .pnp import PnPConfig, confs
from .provenance import fingerprint
from .scene import Scene, scene_of_model
from .verification import VerifyConfig

QUERY_EVERY = 5  # every 5th registered image is a query; also the number of folds


@dataclass
class Fold:
    """One fold of a capture, as :func:`prepare` leaves it on disk: the queries it holds out
    of the reference model and, as the run engine takes it, the scene of the db images'
    model re-triangulated without them (``scene.sfm``)."""

    capture: Capture
    index: int
    scene: Scene
    depth: float  # the scene depth the errors are relative to (:func:`scene_depth`)


def _reference(scene: Capture, shared: Path, out: Path, progress: bool) -> Path:
    from .sfm import reconstruct

    root = Path(shared) / scene.path
    if scene.reference == "7scenes":
        from .datasets.sevenscenes import triangulate_scene

        target = out / "reference" / "model"
        if not (target / "images.bin").exists():
            triangulate_scene(root.parent, root.name, target, progress=progress)
        return target
    return reconstruct(scene.images(shared), out / "reference",
                       single_camera=scene.single_camera)


def scene_depth(model_dir: Path) -> float:
    """Median distance between each observing camera and its 3D point."""
    rec = read_model(model_dir)
    distances = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        center = camera_center(Rigid3d.from_pycolmap(image.cam_from_world()))
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        if ids:
            xyz = np.array([rec.points3D[i].xyz for i in ids])
            distances.append(np.linalg.norm(xyz - center, axis=1))
    if not distances:
        raise DgclocError("the map model has no observations", model_dir)
    return float(np.median(np.concatenate(distances)))


def prepare(capture: Capture, shared: Path, out: Path, index: int = 0,
            progress: bool = True) -> Fold | None:
    """Fold ``index`` of a capture: the reference model, the fold's queries and the map model
    re-triangulated without them (cached); None when the fold holds no image."""
    from .sfm import reference_database, triangulate

    out = Path(out)
    images = capture.images(shared)
    if not images.is_dir():
        raise DgclocError(f"benchmark scene {capture.name!r} not found (is --shared right?)",
                          images)
    reference = _reference(capture, shared, out, progress)
    rec = read_model(reference)
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    cameras, poses = holdout_queries(reference, names, rec)
    query_names = names[index::QUERY_EVERY]
    if not query_names:
        return None
    db_names = [n for n in names if n not in set(query_names)]
    db_model = out / f"fold{index}" / "db_model"
    database = reference_database(reference)
    database = database if database.is_file() else None  # 7Scenes: no reference SfM
    stamp = fingerprint(reference=scene_map.model_digest(reference), db=db_names,
                        features="reference database" if database else "own")
    record = out / f"fold{index}" / "db_model.json"
    if not (record.exists() and json.loads(record.read_text()).get("fingerprint") == stamp):
        triangulate(images, {n: cameras[n] for n in db_names}, {n: poses[n] for n in db_names},
                    db_model, progress=progress, database=database)
        write_text_atomic(record, json.dumps({"fingerprint": stamp, "db_images": db_names}))
    fold_scene = scene_of_model(images, db_model, {n: cameras[n] for n in query_names},
                                {n: poses[n] for n in query_names}, progress=progress)
    return Fold(capture, index, fold_scene, scene_depth(db_model))


class DetectorInputs(NamedTuple):
    """What one detector's runs on a fold share."""

    files: StageFiles  # features, map, retrieval
    extract_s: float  # per query
    map_mb: float  # the descriptor-free map file
    descriptor_mb: float  # what one descriptor per observation would add


def label_parts(label: str) -> tuple[str, str]:
    """(matcher, detector) of a run label: ``dgcgnn``, ``dgcgnn@xfeat`` (DGC-GNN on XFeat
    keypoints), ``dgcgnn+adapt5min`` (adapted weights), ``lighterglue`` (its own detector)."""
    base, _, detector = label.split("+")[0].partition("@")
    return base, detector or matchers.native_detector(base)


def detector_suffix(detector: str) -> str:
    """A detector's files beside SIFT's in a fold's run folder (``features-xfeat.h5``)."""
    return "" if detector == "sift" else f"-{detector}"


def fold_topk(fold: Fold) -> int:
    """The retrieval depth of a fold: top-10, or every db image of a smaller map."""
    return min(layout.TOPK, len(fold.scene.db_names))


def detector_inputs(fold: Fold, out: Path, detector: str, progress: bool) -> DetectorInputs:
    """One detector's features, map and retrieval of a fold in ``out`` (each reused by its
    provenance), its query extraction time and map sizes."""
    stage = prepare_stages(fold.scene, out, detector, topk=fold_topk(fold), progress=progress,
                           suffix=detector_suffix(detector))
    info = stage.smap.info(stage.map_path)
    return DetectorInputs(stage, query_extract_time(fold.scene, stage.features, detector),
                          info["file_mb"], info["descriptor_map_mb"])


def run_fold(fold: Fold, out: Path, matcher_names: Sequence[str],
             solvers: Sequence[str], matcher_options: dict | None = None,
             progress: bool = True) -> list[RunRecord]:
    """Every matcher × solver on one fold; verification is recorded, not applied. Each
    detector has its own features, map (re-triangulated for learned keypoints) and
    retrieval; SIFT's files keep their names."""
    out = Path(out)
    scene = fold.scene
    topk = fold_topk(fold)
    stages: dict[str, DetectorInputs] = {}

    def inputs(detector: str) -> DetectorInputs:
        if detector not in stages:
            stages[detector] = detector_inputs(fold, out, detector, progress)
        return stages[detector]

    records = []
    for name in matcher_names:
        # "dgcgnn+adapt5min": the dgcgnn matcher with that label's options (adapted weights)
        base, detector = label_parts(name)
        stage = inputs(detector)
        feature_path, smap = stage.files.features, stage.files.smap
        matcher = matchers.create(base, **(matcher_options or {}).get(name, {}))
        matches_path = out / f"matches-{name}.h5"
        lists = stage.files.lists(topk, scene.queries)
        timing = out / f"matches-{name}.time.json"
        if not matches_fresh(stage.files, matcher, topk, scene.queries, matches_path) \
                or not timing.exists():
            warm_up = out / f"matches-{name}-warmup.h5"  # weights loaded, kernels prepared
            first = dict(list(scene.queries.items())[:1])
            match_stage.main(feature_path, smap, lists, first, warm_up, matcher, topk,
                             progress=False)
            warm_up.unlink()
            start = time.perf_counter()
            match_stage.main(feature_path, smap, lists, scene.queries, matches_path,
                             matcher, topk, progress=progress)
            write_text_atomic(timing, json.dumps(
                {"per_query_s": (time.perf_counter() - start) / len(scene.queries)}))
        match_time = json.loads(timing.read_text())["per_query_s"]
        for solver in solvers:
            pnp = replace(confs["default"], solver=solver)
            results, _ = localize_all(feature_path, smap, matches_path, scene.queries, pnp,
                                      progress=False, verify=VerifyConfig(enabled=False))
            write_poses(out / f"poses-{name}-{solver}.txt",
                        {r.name: r.estimate for r in results if r.estimate is not None})
            run = RunRecord(fold.capture.name, fold.capture.split, name, solver,
                            fold.depth)  # one fold; merge_folds joins them
            for r in results:
                err = pose_error(r.name, r.estimate, scene.gt[r.name])
                run.queries.append(QueryRecord(
                    r.name, r.estimate is not None, err.center_error / fold.depth,
                    err.rotation_deg,
                    None if r.verification is None else r.verification.to_dict(),
                    r.num_matches, match_time + r.time_s, stage.extract_s,
                    stage.map_mb + (stage.descriptor_mb if matcher.needs_descriptors else 0.0)))
            records.append(run)
    return records


def query_extract_time(scene: Scene, feature_path: Path, detector: str) -> float:
    """Seconds per query to extract its features, as a user's query would be: the queries
    alone, into a scratch file, after one untimed run that loads the detector. Cached beside
    ``feature_path`` (``.time.json``) for that file's fingerprint."""
    timing = feature_path.with_suffix(".time.json")
    features = features_provenance(feature_path).fingerprint
    cached = json.loads(timing.read_text()) if timing.exists() else {}
    if cached.get("features") != features:
        scratch = feature_path.with_name(f"{feature_path.stem}-timing.h5")
        queries = sorted(scene.queries)
        extract_stage.main(scene.images, scratch, queries[:1], detector, overwrite=True,
                           progress=False)  # the detector loaded and run once, untimed
        start = time.perf_counter()
        extract_stage.main(scene.images, scratch, queries, detector, overwrite=True,
                           progress=False)
        cached = {"features": features,
                  "extract_per_query_s": (time.perf_counter() - start) / len(scene.queries)}
        scratch.unlink()
        write_text_atomic(timing, json.dumps(cached))
    return cached["extract_per_query_s"]


def adapt_budgets(minutes: Sequence[float] = (), steps: Sequence[int] = ()) -> list[dict]:
    """The adaptation budgets asked for, smallest first within each kind: ``{"minutes": m}`` or
    ``{"steps": n}`` (steps do not depend on how busy the machine is; minutes are what a user
    sets)."""
    for budget in minutes:
        check_number("--adapt-minutes", budget, POSITIVE)
    for budget in steps:
        check_number("--adapt-steps", budget, Bounds(low=1, integer=True))
    return [{"minutes": m} for m in sorted(minutes)] + [{"steps": n} for n in sorted(steps)]


def adapted_label(budget: dict) -> str:
    """The matcher label of DGC-GNN adapted with ``budget`` (dgcgnn+adapt5min, …30steps)."""
    if "minutes" in budget:
        return f"dgcgnn+adapt{budget['minutes']:g}min"
    return f"dgcgnn+adapt{budget['steps']}steps"


def adapted_matchers(fold: Fold, out: Path, budgets: Sequence[dict],
                     recipe: AdaptConfig, progress: bool = True) -> dict[str, dict]:
    """DGC-GNN adapted to the fold's map (its db images only) for each budget, one run
    continued from budget to budget: label → matcher options."""
    from . import adapt

    options = {}
    for budget in budgets:
        label = adapted_label(budget)
        weights = out / f"adapted-{label.split('+adapt')[1]}.pt"
        try:
            adapt.main(fold.scene.images, fold.scene.sfm, weights,
                       replace(recipe, minutes=budget.get("minutes"), steps=budget.get("steps")),
                       workdir=out / "adapt", progress=progress)
        except adapt.NoSamplesError as err:
            # Nothing to adapt on (e.g. stairs' maps of ~20 points): the adapted run is the
            # start weights, so every scene keeps its queries in the comparison.
            logger.warning(f"{fold.capture.name} fold {fold.index}: {err}; the adapted "
                           "run uses the start weights")
            weights = recipe.start_weights()
        options[label] = {"weights": weights}
    return options


def main(
    shared: Path,
    output: Path,
    scene_names: Sequence[str] = (),
    split: str = "all",
    matcher_names: Sequence[str] = ("sift-nn", "dgcgnn"),
    solvers: Sequence[str] = ("opencv", "pycolmap"),
    matcher_options: dict | None = None,
    folds: int = QUERY_EVERY,
    progress: bool = True,
    console: Console | None = None,
    adapt_minutes: Sequence[float] = (),
    adapt_recipe: AdaptConfig | None = None,
    adapt_steps: Sequence[int] = (),
    scene_cache: Path | None = None,
    cluster: ClusterConfig | None = None,
) -> Path:
    """Prepare and run the benchmark; write ``records.json``, the tables and the plots.

    ``adapt_minutes`` adds DGC-GNN adapted to each fold's map (``dgcloc adapt``) for each of
    these budgets, as the matchers ``dgcgnn+adapt<N>min`` (``adapt_steps``: budgets in steps,
    ``dgcgnn+adapt<N>steps``). The prepared folds (reference SfM, fold maps) live in
    ``scene_cache`` (default ``output/scenes``), so runs with other outputs can share them.
    With a ``cluster``, the (scene, fold, matcher) units run on it (:func:`run_sharded`)."""
    check_number("--folds", folds, Bounds(low=1, high=QUERY_EVERY, integer=True))
    for name in matcher_names:  # unknown matchers, detectors and mismatches: refused now
        if "+" in name and name not in (matcher_options or {}):
            raise DgclocError(f"{name}: a label with '+' names a variant whose options are given "
                              "with it (matcher_options); adapted DGC-GNN runs are added by "
                              "--adapt-minutes or --adapt-steps, not named")
        base, detector = label_parts(name)
        given = dict((matcher_options or {}).get(name, {}))
        matchers.check_options(base, given)
        if given.get("weights") is not None and not Path(given["weights"]).is_file():
            raise DgclocError("weights not found", Path(given["weights"]))
        extract_stage.ExtractConfig(detector=detector)
        needed = matchers.required_detector(base)
        if needed is not None and needed != detector:
            raise DgclocError(f"{name}: {base} matches {needed} descriptors, not {detector}'s")

    console = console or Console()
    for solver in solvers:
        PnPConfig(solver=solver)  # refuse an unknown solver before any work
    budgets = adapt_budgets(adapt_minutes, adapt_steps)
    output = Path(output)
    scene_cache = Path(scene_cache) if scene_cache is not None else output / "scenes"
    captures = select_scenes(scene_names, split)
    recipe = adapt_recipe or AdaptConfig()
    if cluster is not None and cluster.distributed:
        from .distributed import cluster_client

        with cluster_client(cluster, console) as client:
            records = run_sharded(client, captures, shared, output, scene_cache, folds,
                                  matcher_names, solvers, matcher_options or {}, budgets, recipe,
                                  progress, console)
        save_records(output / "records.json", records)
        return write_report(merge_folds(records), output, console=console)
    records: list[RunRecord] = []
    for capture in captures:
        for index in range(folds):
            fold = prepare(capture, shared, scene_cache / capture.name, index, progress)
            if fold is None:
                continue
            print_fold(console, fold)
            run_dir = output / "runs" / capture.name / f"fold{index}"
            adapted = adapted_matchers(fold, run_dir, budgets, recipe,
                                       progress) if budgets else {}
            records += run_fold(fold, run_dir, [*matcher_names, *adapted], solvers,
                                {**(matcher_options or {}), **adapted}, progress)
            save_records(output / "records.json", records)
    return write_report(merge_folds(records), output, console=console)


def print_fold(console: Console, fold: Fold) -> None:
    """The line that opens a fold's runs: its queries, db images and depth."""
    n_q, n_db = len(fold.scene.queries), len(fold.scene.db_names)
    console.print(f"[bold]{fold.capture.name}[/] ({fold.capture.split}) fold {fold.index}: "
                  f"{n_q} {'query' if n_q == 1 else 'queries'}, {n_db} db images, "
                  f"depth {fold.depth:.3g}")


def run_sharded(client, captures: Sequence[Capture], shared: Path, output: Path,
                scene_cache: Path, folds: int, matcher_names: Sequence[str],
                solvers: Sequence[str], matcher_options: dict, budgets: Sequence[dict],
                recipe: AdaptConfig, progress: bool, console: Console) -> list[RunRecord]:
    """The benchmark's units on a Dask cluster: each scene's reference model once, each fold
    prepared once (its map model triangulated), each detector's features, map and retrieval
    once per fold, the adaptations once per fold, then one task per (scene, fold, matcher
    label), which waits for the files it reads, so no two tasks write the same file. The
    workers share the output folder and the shared data (a shared file system beyond one
    machine). Records come back in the serial run's order."""
    from rich.progress import Progress

    from .distributed import require_dask

    dist = require_dask()
    labels = [*matcher_names, *(adapted_label(b) for b in budgets)]
    units = []  # (fold future, label futures) per (capture, fold), in serial order
    for capture in captures:
        cache = scene_cache / capture.name
        # the reference model first: every fold's model is triangulated from it
        reference = client.submit(_reference, capture, shared, cache, False, pure=False)
        for index in range(folds):
            run_dir = output / "runs" / capture.name / f"fold{index}"
            where = (capture, shared, cache, index)
            fold = client.submit(_fold_task, *where, reference, pure=False)
            stages = {d: client.submit(_stages_task, *where, run_dir, d, fold, pure=False)
                      for d in dict.fromkeys(label_parts(n)[1] for n in labels)}
            adapted = client.submit(_adapt_task, *where, run_dir, budgets, recipe, fold,
                                    pure=False) if budgets else None
            runs = [client.submit(_label_task, *where, run_dir, label, solvers,
                                  matcher_options.get(label, {}), stages[label_parts(label)[1]],
                                  adapted, pure=False) for label in labels]
            units.append((fold, runs))
    every = [f for fold, runs in units for f in (fold, *runs)]
    with Progress(disable=not progress) as bar:
        task = bar.add_task("benchmark units", total=len(every))
        for _ in dist.as_completed(every):
            bar.advance(task)
    records = []
    for fold, runs in units:
        if fold.result() is None:
            continue
        for run in runs:
            records += run.result()
    return records


def _fold_task(capture: Capture, shared: Path, cache: Path, index: int,
               reference: Path) -> bool | None:
    """A fold prepared on a worker (its map model triangulated, cached); None: no queries."""
    return None if prepare(capture, shared, cache, index, progress=False) is None else True


def _stages_task(capture: Capture, shared: Path, cache: Path, index: int, run_dir: Path,
                 detector: str, prepared: bool | None) -> None:
    """One detector's features, map and retrieval of a fold, and its query extraction time."""
    if prepared is not None:
        detector_inputs(prepare(capture, shared, cache, index, progress=False), run_dir,
                        detector, progress=False)


def _adapt_task(capture: Capture, shared: Path, cache: Path, index: int, run_dir: Path,
                budgets: Sequence[dict], recipe: AdaptConfig,
                prepared: bool | None) -> dict[str, dict]:
    """:func:`adapted_matchers` of a fold, on a worker."""
    if prepared is None:
        return {}
    return adapted_matchers(prepare(capture, shared, cache, index, progress=False), run_dir,
                            budgets, recipe, False)


def _label_task(capture: Capture, shared: Path, cache: Path, index: int, run_dir: Path,
                label: str, solvers: Sequence[str], options: dict, stages_ready,
                adapted: dict[str, dict] | None) -> list[RunRecord]:
    """One matcher label on one fold (its files prepared by the tasks it waited for)."""
    fold = prepare(capture, shared, cache, index, progress=False)
    if fold is None:
        return []
    options = {label: {**options, **(adapted or {}).get(label, {})}}
    return run_fold(fold, run_dir, [label], solvers, options, progress=False)
