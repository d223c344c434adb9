"""``dgcloc demo``: the whole pipeline on the bundled Sacré-Cœur photos, leave-one-out.

A reference model is reconstructed from all ten photos (its poses are the ground truth).
Each photo is then localized against a map built without it: its observations removed
and points left with fewer than two observations dropped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track

from . import features as extract_stage
from . import matchers, scene_map
from .evaluation import DEFAULT_THRESHOLDS, evaluate_poses
from .geometry import camera_center
from .io.atomic import atomic_path, write_text_atomic
from .io.features import features_provenance, open_h5, read_features, read_features_many
from .io.matches import write_query_matches
from .io.text import write_pairs
from .localize import PnPConfig
from .match import match_query, point_index_by_id, query_view
from .match import provenance as match_provenance
from .pairs import retrieval_pairs
from .pipeline import (
    RunConfig,
    holdout_queries,
    localize_query,
    run_facts,
    write_pose_outputs,
)
from .provenance import Provenance, write_h5
from .report import comparison_table, print_report, write_report
from .sfm import reconstruct
from .verification import default_for

DEMO_IMAGES = Path(__file__).parent / "data" / "sacre_coeur"
UNITS = "SfM units"


def scene_scale(cam_centers: np.ndarray) -> float:
    """Median distance of the cameras to their centroid: the scale errors are relative to."""
    return float(np.median(np.linalg.norm(cam_centers - cam_centers.mean(0), axis=1)))


def default_matchers() -> list[str]:
    """The SIFT baseline, with DGC-GNN beside it when its weights ship (docs/model_card.md)."""
    from . import DEFAULT_WEIGHTS

    return ["sift-nn", "dgcgnn"] if DEFAULT_WEIGHTS.exists() else ["sift-nn"]


def main(
    workdir: Path = Path("outputs/demo"),
    matchers_to_run: Sequence[str] | None = None,
    topk: int = 10,
    progress: bool = True,
    console: Console | None = None,
    matcher_options: Mapping[str, Mapping] | None = None,
) -> dict[str, Path]:
    """Run the demo; ``matcher_options`` maps a matcher name to its options (e.g. weights)."""
    console = console or Console()
    matchers_to_run = list(matchers_to_run or default_matchers())
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    console.print("[bold]1/5[/] reference SfM model of the bundled photos (pycolmap)")
    model_dir = reconstruct(DEMO_IMAGES, workdir / "sfm")
    timings["reference_sfm"] = time.perf_counter() - t

    t = time.perf_counter()
    console.print("[bold]2/5[/] SIFT keypoints + colours")
    feature_path = workdir / "features.h5"
    extract_stage.main(DEMO_IMAGES, feature_path, progress=progress)
    timings["extract"] = time.perf_counter() - t

    t = time.perf_counter()
    console.print("[bold]3/5[/] descriptor-free map")
    full_map = scene_map.build_map(scene_map.read_model(model_dir), feature_path, progress=False)
    features_prov = features_provenance(feature_path)
    full_map.provenance = Provenance.create(
        "map", scene_map.map_settings(model_dir), {"features": features_prov.fingerprint})
    full_map.save(workdir / "map.h5")
    names = full_map.image_names
    cameras, gt = holdout_queries(model_dir, names)
    timings["map"] = time.perf_counter() - t

    t = time.perf_counter()
    console.print("[bold]4/5[/] retrieval (VLAD on RootSIFT), leave-one-out")
    retrieval = retrieval_pairs(feature_path, names, names, topk)
    write_pairs(workdir / "pairs-query.txt", retrieval)
    timings["pairs"] = time.perf_counter() - t

    feats = read_features_many(feature_path, names)
    centers = np.array([camera_center(p) for p in gt.values()])
    scale = scene_scale(centers)
    pnp = PnPConfig()
    outputs: dict[str, Path] = {}
    evaluations = {}
    refused: dict[str, int] = {}
    for rank, matcher_name in enumerate(matchers_to_run):
        matcher = matchers.create(matcher_name, **(matcher_options or {}).get(matcher_name, {}))
        # The first matcher's files go to the work directory itself (poses.txt, report.json),
        # the others' to a folder each.
        sub = workdir if rank == 0 else workdir / matcher_name
        sub.mkdir(parents=True, exist_ok=True)
        t_match = t_loc = 0.0
        results = []
        matches_path = sub / f"matches-{matcher_name}.h5"
        verify = default_for(matcher_name)
        lists = {name: retrieval[name][:topk] for name in names}
        # Each query is matched against the map without it (leave-one-out).
        base = match_provenance(features_prov, full_map, lists, matcher, topk, cameras)
        prov = Provenance.create("match", {**base.settings, "leave_one_out": True}, base.inputs)
        with atomic_path(matches_path) as tmp, open_h5(tmp, "w") as fd:
            write_h5(fd, prov)
            for name in track(names, description=f"5/5 {matcher_name}", disable=not progress):
                t = time.perf_counter()
                loo_map = full_map.without_images([name])
                q = query_view(name, feats[name], cameras[name])
                m = match_query(matcher, q, loo_map, lists[name], feats)
                write_query_matches(fd, name, m)
                t_match += time.perf_counter() - t
                t = time.perf_counter()
                keypoints = read_features(feature_path, name, with_descriptors=False).keypoints
                results.append(localize_query(
                    name, keypoints[m.keypoint_index], point_index_by_id(loo_map, m.point3D_id),
                    loo_map, m.db_images, cameras[name], feats[name].image_size, pnp, verify))
                t_loc += time.perf_counter() - t
        poses_path, _ = write_pose_outputs(
            sub / "poses.txt", results, pnp, cameras,
            {"features": features_prov.fingerprint, "map": full_map.provenance.fingerprint,
             "matches": prov.fingerprint}, verify)
        stage_times = {**timings, "match": t_match, "localize": t_loc}
        evaluation = evaluate_poses(
            {r.name: r.cam_from_world for r in results}, gt, names, DEFAULT_THRESHOLDS
        )
        evaluations[matcher_name] = evaluation
        refused[matcher_name] = sum(r.rejected_pose is not None for r in results)
        extra = run_facts(full_map, workdir / "map.h5", results, RunConfig(matcher_name, topk=topk))
        extra["protocol"] = "leave-one-out on the bundled Sacré-Cœur photos"
        extra["scene_scale"] = scale
        extra["median_center_error_relative"] = evaluation.hloc.median_translation / scale
        title = f"dgcloc demo: Sacré-Cœur leave-one-out ({matcher_name})"
        paths = write_report(evaluation, sub, title=title, units=UNITS, timings=stage_times,
                             extra=extra)
        print_report(evaluation, title=title, units=UNITS, console=console, timings=stage_times)
        console.print(
            f"median camera-centre error = {evaluation.hloc.median_translation:.4g} {UNITS} = "
            f"{100 * extra['median_center_error_relative']:.2f} % of the scene scale "
            f"({scale:.3g} {UNITS}, median camera distance to the centroid)"
        )
        outputs.update({f"{matcher_name}:{k}": v for k, v in paths.items()})
        outputs[f"{matcher_name}:poses"] = poses_path
    if len(evaluations) > 1:
        table = comparison_table(evaluations, UNITS)
        write_text_atomic(workdir / "comparison.md", f"# Sacré-Cœur leave-one-out\n\n{table}")
        console.print("\n[bold]side by side[/] (hloc protocol: camera-centre error, "
                      "failures count as ∞)")
        for name, ev in evaluations.items():
            console.print(
                f"  {name:10s} localized {ev.hloc.n_localized}/{ev.hloc.n_queries} "
                f"({refused[name]} weak poses refused by verification), median "
                f"{ev.hloc.median_translation:.4g} {UNITS} / {ev.hloc.median_rotation_deg:.3g}°, "
                f"recall {100 * ev.hloc.recall[ev.thresholds[1]]:.0f} % at "
                f"{ev.thresholds[1].label(UNITS)}")
        console.print(
            "  These ten tourist photos are the hard, wide-baseline case. The benchmark of ten "
            "real captures (docs/localization_benchmark.md) shows where the shipped DGC-GNN "
            "localizes (about half of the validation queries: indoor objects, an aerial set) "
            "and where it does not; verification refuses its wrong poses instead of "
            "reporting them.")
        outputs["comparison"] = workdir / "comparison.md"
    console.print(f"[bold green]outputs[/] in {workdir.resolve()}:")
    for key, path in outputs.items():
        console.print(f"  {key:20s} {path}")
    (workdir / "demo_summary.json").write_text(json.dumps(
        {k: {"n_localized": e.hloc.n_localized, "n_queries": e.hloc.n_queries,
             "n_refused": refused[k],
             "median_center_error": e.hloc.median_translation,
             "median_rotation_deg": e.hloc.median_rotation_deg} for k, e in evaluations.items()},
        indent=2))
    return outputs
