"""LighterGlue's cost settings on the localization benchmark, and its idle timing.

    python pipelines/localization_benchmark/lighterglue_settings.py run --split validation \
        --output outputs/lighterglue-val
    python pipelines/localization_benchmark/lighterglue_settings.py retime \
        outputs/lighterglue-val outputs/lighterglue-val-idle --split validation

``run``: the benchmark with SIFT-NN, DGC-GNN, XFeat-NN, LighterGlue at its defaults (all
1,024 query keypoints against the first 3 retrieved images) and the variants below (the
query's strongest N keypoints ``q``, the first N retrieved db images ``i``; ``full`` is every
keypoint against every image; ``q512`` the previous default). The defaults were chosen on the
validation split, each variant with its own verification rule (docs/localization_benchmark.md,
"Verification with a margin"); the evaluation split is run with the defaults, for the report
only. ``--scene`` runs some scenes (the dense captures were run with ``--folds 3``).

``retime``: the timed stages again (the query's extraction, matching, PnP) on copies of a run's
folds, with its features, maps and retrieval reused, for a machine with nothing else running.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from dgcloc import benchmark
from dgcloc.layout import shared_folder

VARIANTS = {
    "lighterglue+full": {"max_query_keypoints": 1024, "max_db_images": 10},
    "lighterglue+i5": {"max_query_keypoints": 1024, "max_db_images": 5},
    "lighterglue+q512": {"max_query_keypoints": 512, "max_db_images": 3},
    "lighterglue+q512i5": {"max_query_keypoints": 512, "max_db_images": 5},
}
BASELINES = ("sift-nn", "dgcgnn", "xfeat-nn", "lighterglue")


def labels(split: str) -> list[str]:
    return [*BASELINES, *(VARIANTS if split == "validation" else ())]


def run(split: str, output: Path, folds: int, scene_cache: Path | None,
        scenes: tuple[str, ...] = ()) -> Path:
    return benchmark.main(shared_folder(), output, scene_names=scenes, split=split,
                          matcher_names=labels(split), matcher_options=VARIANTS, folds=folds,
                          progress=False, scene_cache=scene_cache)


def copy_untimed(source: Path, target: Path, folds: int) -> None:
    """The fold runs of ``source`` without their timings, matches and poses."""
    if target.exists():
        shutil.rmtree(target)
    for run_dir in sorted((source / "runs").glob("*/fold*")):
        if int(run_dir.name.removeprefix("fold")) >= folds:
            continue
        out = target / "runs" / run_dir.parent.name / run_dir.name
        out.mkdir(parents=True)
        for f in run_dir.iterdir():
            if f.is_dir():
                shutil.copytree(f, out / f.name)
            elif not (f.name.startswith(("matches-", "poses-")) or f.name.endswith(".time.json")):
                shutil.copy2(f, out / f.name)


def retime(source: Path, target: Path, split: str, folds: int,
           scene_cache: Path | None, scenes: tuple[str, ...] = ()) -> Path:
    copy_untimed(source, target, folds)
    return run(split, target, folds, scene_cache or source / "scenes", scenes)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run_parser = sub.add_parser("run")
    run_parser.add_argument("--output", type=Path, required=True)
    retime_parser = sub.add_parser("retime")
    retime_parser.add_argument("source", type=Path)
    retime_parser.add_argument("target", type=Path)
    for p in (run_parser, retime_parser):
        p.add_argument("--split", choices=("validation", "evaluation"), required=True)
        p.add_argument("--folds", type=int, default=benchmark.QUERY_EVERY)
        p.add_argument("--scene-cache", type=Path, default=None,
                       help="prepared scenes to share (default: OUTPUT/scenes)")
        p.add_argument("--scene", action="append", default=[], help="only these scenes")
    args = parser.parse_args()
    if args.command == "run":
        run(args.split, args.output, args.folds, args.scene_cache, tuple(args.scene))
    else:
        retime(args.source, args.target, args.split, args.folds, args.scene_cache,
               tuple(args.scene))
