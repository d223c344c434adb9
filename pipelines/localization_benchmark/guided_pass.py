"""The pose-guided second pass (dgcloc/guided.py) on a finished localization benchmark run.

    python pipelines/localization_benchmark/guided_pass.py outputs/benchmark-val \
        --matcher dgcgnn --output outputs/benchmark-val-guided

Each fold's features, map and matches are reused (``OUT/runs/SCENE/foldN``); only PnP runs
again, with the guided pass after it, for both solvers. The records carry the label
``MATCHER+guided`` and the source run's extraction time, matching time and map size (the
pass's own time is added), so ``tune_verification.py`` can choose its rule beside the others.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from dgcloc import benchmark
from dgcloc.benchmark_records import QueryRecord, RunRecord, load_records, merge_folds, save_records
from dgcloc.benchmark_scenes import SCENES as BENCHMARK_SCENES
from dgcloc.evaluation import pose_error
from dgcloc.guided import GuidedConfig
from dgcloc.io.features import read_features
from dgcloc.io.matches import read_all_matches
from dgcloc.layout import shared_folder
from dgcloc.localize import localize_query
from dgcloc.pnp import confs
from dgcloc.scene_map import load_inputs
from dgcloc.verification import VerifyConfig

SCENES = {s.name: s for s in BENCHMARK_SCENES}


def relocalize(source: Path, matcher: str, conf: GuidedConfig,
               scene_cache: Path | None = None) -> list[RunRecord]:
    """The guided runs of ``matcher`` for every fold of the benchmark output ``source``."""
    source = Path(source)
    scene_cache = scene_cache or source / "scenes"
    original = {(r.scene, r.solver): {q.name: q for q in r.queries}
                for r in merge_folds(load_records(source / "records.json"))
                if r.matcher == matcher}
    records = []
    for fold_dir in sorted(source.glob("runs/*/fold*")):
        scene = SCENES[fold_dir.parent.name]
        prepared = benchmark.prepare(scene, shared_folder(), scene_cache / scene.name,
                                     int(fold_dir.name.removeprefix("fold")), progress=False)
        matches_path = fold_dir / f"matches-{matcher}.h5"
        recorded = original.get((scene.name, "opencv"), {})
        if prepared is None or not matches_path.exists() \
                or not set(prepared.scene.queries) <= set(recorded):
            continue  # a fold the source run has not finished
        _, smap = load_inputs(fold_dir / "features.h5", fold_dir / "map.h5")
        matches = read_all_matches(matches_path)
        for solver in ("opencv", "pycolmap"):
            pnp = replace(confs["default"], solver=solver)
            run = RunRecord(scene.name, scene.split, f"{matcher}+guided", solver,
                                      prepared.depth)
            for name, camera in prepared.scene.queries.items():
                features = read_features(fold_dir / "features.h5", name,
                                         with_descriptors=False)
                r = localize_query(name, matches[name], features, camera, smap, pnp,
                                   VerifyConfig(enabled=False), guided=conf)
                before = original[(scene.name, solver)][name]
                err = pose_error(name, r.estimate, prepared.scene.gt[name])
                run.queries.append(QueryRecord(
                    name, r.estimate is not None, err.center_error / prepared.depth,
                    err.rotation_deg, None if r.verification is None else r.verification.to_dict(),
                    r.num_matches, before.time_s + r.time_s, before.extract_s, before.map_mb))
            records.append(run)
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="a benchmark output (records.json, runs/)")
    parser.add_argument("--matcher", default="dgcgnn")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--scene-cache", type=Path, help="default SOURCE/scenes")
    args = parser.parse_args()
    records = relocalize(args.source, args.matcher, GuidedConfig(), args.scene_cache)
    args.output.mkdir(parents=True, exist_ok=True)
    save_records(args.output / "records.json", records)
    print(f"{sum(len(r.queries) for r in records)} query results → {args.output}/records.json")


if __name__ == "__main__":
    main()
