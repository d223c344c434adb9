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
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
from rich.console import Console

from . import features as extract_stage
from . import match as match_stage
from . import matchers, scene_map
from .adapt import AdaptConfig
from .errors import DgclocError
from .evaluation import pose_error
from .geometry import Camera, Rigid3d, camera_center
from .io.atomic import write_text_atomic
from .io.features import features_provenance
from .io.text import read_pairs, write_pairs, write_poses
from .localize import localize_all
from .log import logger
from .options import POSITIVE, Bounds, check_number
from .pairs import retrieval_pairs
from .pnp import PnPConfig, confs
from .provenance import existing_fingerprint, fingerprint
from .verification import Verification, VerifyConfig

Split = Literal["validation", "evaluation"]
THRESHOLDS = ((0.01, 2.0), (0.05, 10.0))  # (fraction of the scene depth, degrees)
PRECISION_THRESHOLD = THRESHOLDS[1]
QUERY_EVERY = 5  # every 5th registered image is a query; also the number of folds
TOPK = 10


@dataclass(frozen=True)
class BenchmarkScene:
    """One real capture of the benchmark; ``path`` is relative to the shared folder."""

    name: str
    path: str
    split: Split
    reference: Literal["sfm", "7scenes"]
    licence: str
    kind: str
    # one camera for all photos: a fixed lens whose files carry no focal length
    single_camera: bool = False

    def images(self, shared: Path) -> Path:
        root = Path(shared) / self.path
        return root / "images" if (root / "images").is_dir() else root


SCENES: tuple[BenchmarkScene, ...] = (
    BenchmarkScene("british_museum", "data/train/vggsfm_british_museum", "validation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "Internet photos, landmark facade"),
    # Not trained on by the shipped model; a model trained on them must drop them from here.
    BenchmarkScene("et", "data/train/bundler_et", "validation", "sfm", "GPL",
                   "plush toy on books, indoor"),
    BenchmarkScene("kermit", "data/train/bundler_kermit", "validation", "sfm", "GPL",
                   "plush toy on a chair, indoor"),
    BenchmarkScene("copr", "data/train/odm_copr", "validation", "sfm", "CC BY-SA 4.0",
                   "low-altitude aerial, coastal dunes"),
    # A dense museum capture (CC BY-NC-SA 4.0, evaluation only): square crops of one camera
    # whose focal tag was removed, so one shared camera (its SOURCE.md).
    BenchmarkScene("alexander", "data/train/vork_alexander", "validation", "sfm",
                   "CC BY-NC-SA 4.0 (evaluation only)", "marble head in a gallery, dense",
                   single_camera=True),
    # Not trained on by the shipped model (Apache-2.0, so a later model may train on it and
    # must then drop it from here).
    BenchmarkScene("viking", "data/train/sfm_viking", "validation", "sfm", "Apache-2.0",
                   "painted figurine, ring of views, dense"),
    BenchmarkScene("kitchen", "data/train/vggsfm_kitchen", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "LEGO on a table, indoor 360°"),
    BenchmarkScene("apple", "data/train/vggsfm_apple", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "object on a table, indoor"),
    BenchmarkScene("s06", "data/train/vggsfm_s06", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "building entrance, outdoor"),
    BenchmarkScene("statue", "data/train/vggsfm_statue", "evaluation", "sfm",
                   "CC BY-NC 4.0 (evaluation only)", "statue in a station hall"),
    BenchmarkScene("stairs", "data/real/7scenes_stairs_kapture", "evaluation", "7scenes",
                   "MSR-LA (7-Scenes)", "7Scenes RGB-D frames, indoor"),
    BenchmarkScene("sacre_coeur", "data/real/hloc_sacre_coeur/mapping", "evaluation", "sfm",
                   "Flickr CC (hloc demo)", "tourist photos, wide baseline"),
)


def select_scenes(names: Sequence[str] = (), split: str = "all") -> list[BenchmarkScene]:
    """The scenes named, or those of ``split`` (validation | evaluation | all)."""
    if split not in ("validation", "evaluation", "all"):
        raise DgclocError(f"--split must be validation, evaluation or all, got {split!r}")
    by_name = {s.name: s for s in SCENES}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise DgclocError(f"unknown benchmark scene {unknown[0]!r}; scenes: "
                          f"{', '.join(by_name)}")
    chosen = [by_name[n] for n in names] if names else list(SCENES)
    return [s for s in chosen if split == "all" or s.split == split]


@dataclass
class PreparedScene:
    """The inputs of one benchmark scene, as :func:`prepare` leaves them on disk."""

    scene: BenchmarkScene
    fold: int
    images: Path
    db_model: Path
    queries: dict[str, Camera]
    gt: dict[str, Rigid3d]
    db_names: list[str]
    depth: float


def _reference(scene: BenchmarkScene, shared: Path, out: Path, progress: bool) -> Path:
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
    rec = scene_map.read_model(model_dir)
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


def prepare(scene: BenchmarkScene, shared: Path, out: Path, fold: int = 0,
            progress: bool = True) -> PreparedScene | None:
    """Reference model, the queries of ``fold`` and the map model re-triangulated without them
    (cached); None when the fold holds no image."""
    from .sfm import reference_database, triangulate

    out = Path(out)
    images = scene.images(shared)
    if not images.is_dir():
        raise DgclocError(f"benchmark scene {scene.name!r} not found (is --shared right?)",
                          images)
    reference = _reference(scene, shared, out, progress)
    rec = scene_map.read_model(reference)
    registered = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    cameras = {im.name: Camera.from_pycolmap(rec.cameras[im.camera_id]) for im in registered}
    poses = {im.name: Rigid3d.from_pycolmap(im.cam_from_world()) for im in registered}
    names = [im.name for im in registered]
    query_names = names[fold::QUERY_EVERY]
    if not query_names:
        return None
    db_names = [n for n in names if n not in set(query_names)]
    db_model = out / f"fold{fold}" / "db_model"
    database = reference_database(reference)
    database = database if database.is_file() else None  # 7Scenes: no reference SfM
    stamp = fingerprint(reference=scene_map.model_digest(reference), db=db_names,
                        features="reference database" if database else "own")
    record = out / f"fold{fold}" / "db_model.json"
    if not (record.exists() and json.loads(record.read_text()).get("fingerprint") == stamp):
        triangulate(images, {n: cameras[n] for n in db_names}, {n: poses[n] for n in db_names},
                    db_model, progress=progress, database=database)
        write_text_atomic(record, json.dumps({"fingerprint": stamp, "db_images": db_names}))
    return PreparedScene(scene, fold, images, db_model, {n: cameras[n] for n in query_names},
                         {n: poses[n] for n in query_names}, db_names, scene_depth(db_model))


@dataclass
class QueryRecord:
    """One query of one run: errors relative to the scene depth, verification, time."""

    name: str
    estimated: bool
    translation_rel: float  # camera-centre error / scene depth (inf when no estimate)
    rotation_deg: float
    verification: dict | None
    num_matches: int
    time_s: float  # matching and PnP of this query
    # the query's own feature extraction (its run's mean; None in records from before it was
    # measured); map building is offline and not counted
    extract_s: float | None = None
    # the map this query was localized against, as its matcher needs it: dgcloc's map file,
    # plus one descriptor per observation for the descriptor matchers (None in older records)
    map_mb: float | None = None


class DetectorInputs(NamedTuple):
    """What one detector's runs on a prepared scene share."""

    features: Path
    smap: scene_map.SceneMap
    pairs: Path
    extract_s: float  # per query
    map_mb: float  # the descriptor-free map file
    descriptor_mb: float  # what one descriptor per observation would add


@dataclass
class RunRecord:
    """One matcher × solver on one scene (the queries of all its folds)."""

    scene: str
    split: str
    matcher: str
    solver: str
    depth: float
    queries: list[QueryRecord] = field(default_factory=list)


def label_parts(label: str) -> tuple[str, str]:
    """(matcher, detector) of a run label: ``dgcgnn``, ``dgcgnn@xfeat`` (DGC-GNN on XFeat
    keypoints), ``dgcgnn+adapt5min`` (adapted weights), ``lighterglue`` (its own detector)."""
    base, _, detector = label.split("+")[0].partition("@")
    return base, detector or matchers.native_detector(base)


def run_scene(prepared: PreparedScene, out: Path, matcher_names: Sequence[str],
              solvers: Sequence[str], matcher_options: dict | None = None,
              progress: bool = True) -> list[RunRecord]:
    """Every matcher × solver on one prepared scene; verification is recorded, not applied.
    Each detector has its own features, map (re-triangulated for learned keypoints) and
    retrieval; SIFT's files keep their names."""
    out = Path(out)
    wanted = sorted(set(prepared.db_names) | set(prepared.queries))
    topk = min(TOPK, len(prepared.db_names))
    stages: dict[str, DetectorInputs] = {}

    def inputs(detector: str) -> DetectorInputs:
        if detector not in stages:
            suffix = "" if detector == "sift" else f"-{detector}"
            feature_path = out / f"features{suffix}.h5"
            extract_stage.main(prepared.images, feature_path, wanted, detector,
                               progress=progress)
            map_path = out / f"map{suffix}.h5"
            expected = scene_map.map_provenance(scene_map.map_settings(prepared.db_model),
                                                features_provenance(feature_path))
            if existing_fingerprint(map_path, "map") == expected.fingerprint:
                smap = scene_map.SceneMap.load(map_path)  # re-triangulation is not redone
            else:
                smap = scene_map.main(prepared.db_model, feature_path, map_path,
                                      progress=progress)
            pairs_path = out / f"pairs-query{suffix}.txt"
            write_pairs(pairs_path, retrieval_pairs(feature_path, list(prepared.queries),
                                                    smap.image_names, topk))
            info = smap.info(map_path)
            stages[detector] = DetectorInputs(
                feature_path, smap, pairs_path,
                query_extract_time(prepared, feature_path, detector),
                info["file_mb"], info["descriptor_map_mb"])
        return stages[detector]

    records = []
    for name in matcher_names:
        # "dgcgnn+adapt5min": the dgcgnn matcher with that label's options (adapted weights)
        base, detector = label_parts(name)
        stage = inputs(detector)
        feature_path, smap, pairs_path = stage.features, stage.smap, stage.pairs
        matcher = matchers.create(base, **(matcher_options or {}).get(name, {}))
        matches_path = out / f"matches-{name}.h5"
        lists = match_stage.topk_lists(read_pairs(pairs_path), prepared.queries, smap, topk)
        expected = match_stage.provenance(features_provenance(feature_path), smap, lists,
                                          matcher, topk, prepared.queries)
        timing = out / f"matches-{name}.time.json"
        if existing_fingerprint(matches_path, "match") != expected.fingerprint \
                or not timing.exists():
            warm_up = out / f"matches-{name}-warmup.h5"  # weights loaded, kernels prepared
            first = dict(list(prepared.queries.items())[:1])
            match_stage.main(feature_path, smap, lists, first, warm_up, matcher, topk,
                             progress=False)
            warm_up.unlink()
            start = time.perf_counter()
            match_stage.main(feature_path, smap, lists, prepared.queries, matches_path,
                             matcher, topk, progress=progress)
            write_text_atomic(timing, json.dumps(
                {"per_query_s": (time.perf_counter() - start) / len(prepared.queries)}))
        match_time = json.loads(timing.read_text())["per_query_s"]
        for solver in solvers:
            pnp = replace(confs["default"], solver=solver)
            results, _ = localize_all(feature_path, smap, matches_path, prepared.queries, pnp,
                                      progress=False, verify=VerifyConfig(enabled=False))
            write_poses(out / f"poses-{name}-{solver}.txt",
                        {r.name: r.estimate for r in results if r.estimate is not None})
            run = RunRecord(prepared.scene.name, prepared.scene.split, name, solver,
                            prepared.depth)  # one fold; merge_folds joins them
            for r in results:
                err = pose_error(r.name, r.estimate, prepared.gt[r.name])
                run.queries.append(QueryRecord(
                    r.name, r.estimate is not None, err.center_error / prepared.depth,
                    err.rotation_deg,
                    None if r.verification is None else r.verification.to_dict(),
                    r.num_matches, match_time + r.time_s, stage.extract_s,
                    stage.map_mb + (stage.descriptor_mb if matcher.needs_descriptors else 0.0)))
            records.append(run)
    return records


def query_extract_time(prepared: PreparedScene, feature_path: Path, detector: str) -> float:
    """Seconds per query to extract its features, as a user's query would be: the queries
    alone, into a scratch file, after one untimed run that loads the detector. Cached beside
    ``feature_path`` (``.time.json``) for that file's fingerprint."""
    timing = feature_path.with_suffix(".time.json")
    features = features_provenance(feature_path).fingerprint
    cached = json.loads(timing.read_text()) if timing.exists() else {}
    if cached.get("features") != features:
        scratch = feature_path.with_name(f"{feature_path.stem}-timing.h5")
        queries = sorted(prepared.queries)
        extract_stage.main(prepared.images, scratch, queries[:1], detector, overwrite=True,
                           progress=False)  # the detector loaded and run once, untimed
        start = time.perf_counter()
        extract_stage.main(prepared.images, scratch, queries, detector, overwrite=True,
                           progress=False)
        cached = {"features": features,
                  "extract_per_query_s": (time.perf_counter() - start) / len(prepared.queries)}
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


def adapted_matchers(prepared: PreparedScene, out: Path, budgets: Sequence[dict],
                     recipe: AdaptConfig, progress: bool = True) -> dict[str, dict]:
    """DGC-GNN adapted to the fold's map (its db images only) for each budget, one run
    continued from budget to budget: label → matcher options."""
    from . import adapt

    options = {}
    for budget in budgets:
        label = adapted_label(budget)
        weights = out / f"adapted-{label.split('+adapt')[1]}.pt"
        try:
            adapt.main(prepared.images, prepared.db_model, weights,
                       replace(recipe, minutes=budget.get("minutes"), steps=budget.get("steps")),
                       workdir=out / "adapt", progress=progress)
        except adapt.NoSamplesError as err:
            # Nothing to adapt on (e.g. stairs' maps of ~20 points): the adapted run is the
            # start weights, so every scene keeps its queries in the comparison.
            logger.warning(f"{prepared.scene.name} fold {prepared.fold}: {err}; the adapted "
                           "run uses the start weights")
            weights = recipe.start_weights()
        options[label] = {"weights": weights}
    return options


def merge_folds(records: Iterable[RunRecord]) -> list[RunRecord]:
    """One record per scene × matcher × solver, with the queries of every fold."""
    merged: dict[tuple, RunRecord] = {}
    splits = {s.name: s.split for s in SCENES}  # the registry is the one source of the split
    for r in records:
        key = (r.scene, r.matcher, r.solver)
        if key not in merged:
            merged[key] = RunRecord(r.scene, splits.get(r.scene, r.split), r.matcher, r.solver,
                                    r.depth, [])
        merged[key].queries += r.queries
    return list(merged.values())


def accepted(query: QueryRecord, verify: VerifyConfig) -> bool:
    """Whether ``verify`` accepts the query's estimate."""
    if not query.estimated or query.verification is None:
        return False
    if not verify.enabled:
        return True
    return not Verification(**query.verification).failures(verify)


def within(query: QueryRecord, threshold: tuple[float, float]) -> bool:
    return query.translation_rel < threshold[0] and query.rotation_deg < threshold[1]


def summarize(run: RunRecord, verify: VerifyConfig) -> dict:
    """Recall, median errors, accepted-pose precision and time of one run under ``verify``."""
    n = len(run.queries)
    pairs = [(q, accepted(q, verify)) for q in run.queries]
    ok = [q for q, keep in pairs if keep]
    rel = [q.translation_rel if keep else np.inf for q, keep in pairs]
    rot = [q.rotation_deg if keep else 180.0 for q, keep in pairs]
    good = [q for q in ok if within(q, PRECISION_THRESHOLD)]
    return {
        "scene": run.scene, "split": run.split, "matcher": run.matcher, "solver": run.solver,
        "queries": n, "accepted": len(ok),
        **{f"recall@{t:g},{r:g}": sum(within(q, (t, r)) for q in ok) / n for t, r in THRESHOLDS},
        "median_translation_rel": float(np.median(rel)) if n else float("nan"),
        "median_rotation_deg": float(np.median(rot)) if n else float("nan"),
        "precision": len(good) / len(ok) if ok else float("nan"),
        "wrong_accepted": len(ok) - len(good),
        "time_per_query_s": float(np.mean([q.time_s for q in run.queries])) if n else 0.0,
        "extract_per_query_s": float(np.mean([q.extract_s for q in run.queries]))
        if n and all(q.extract_s is not None for q in run.queries) else float("nan"),
        "map_mb": float(np.mean([q.map_mb for q in run.queries]))
        if n and all(q.map_mb is not None for q in run.queries) else float("nan"),
    }


def save_records(path: Path, records: Iterable[RunRecord]) -> None:
    write_text_atomic(path, json.dumps([asdict(r) for r in records], indent=1,
                                       default=_json_default))


def load_records(path: Path) -> list[RunRecord]:
    try:
        data = json.loads(Path(path).read_text())
        return [RunRecord(**{**r, "queries": [QueryRecord(**q) for q in r["queries"]]})
                for r in data]
    except (OSError, ValueError, TypeError, KeyError) as err:
        raise DgclocError(f"not a benchmark records file ({err})", path) from None


def _json_default(value):
    return None if isinstance(value, float) and not np.isfinite(value) else str(value)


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
) -> Path:
    """Prepare and run the benchmark; write ``records.json``, the tables and the plots.

    ``adapt_minutes`` adds DGC-GNN adapted to each fold's map (``dgcloc adapt``) for each of
    these budgets, as the matchers ``dgcgnn+adapt<N>min`` (``adapt_steps``: budgets in steps,
    ``dgcgnn+adapt<N>steps``). The prepared scenes (reference SfM, fold maps) live in
    ``scene_cache`` (default ``output/scenes``), so runs with other outputs can share them."""
    check_number("--folds", folds, Bounds(low=1, high=QUERY_EVERY, integer=True))
    from .benchmark_report import write_report

    for name in matcher_names:  # unknown matchers, detectors and mismatches: refused now
        base, detector = label_parts(name)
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
    records: list[RunRecord] = []
    for scene in select_scenes(scene_names, split):
        for fold in range(folds):
            prepared = prepare(scene, shared, scene_cache / scene.name, fold, progress)
            if prepared is None:
                continue
            n_q, n_db = len(prepared.queries), len(prepared.db_names)
            console.print(f"[bold]{scene.name}[/] ({scene.split}) fold {fold}: "
                          f"{n_q} {'query' if n_q == 1 else 'queries'}, {n_db} db images, "
                          f"depth {prepared.depth:.3g}")
            run_dir = output / "runs" / scene.name / f"fold{fold}"
            adapted = adapted_matchers(prepared, run_dir, budgets,
                                       adapt_recipe or AdaptConfig(), progress) if budgets else {}
            records += run_scene(prepared, run_dir, [*matcher_names, *adapted], solvers,
                                 {**(matcher_options or {}), **adapted}, progress)
            save_records(output / "records.json", records)
    return write_report(merge_folds(records), output, console=console)
