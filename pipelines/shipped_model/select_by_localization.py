"""Choose among trained weights by localization on the benchmark's validation scenes only.

    python pipelines/shipped_model/select_by_localization.py RUN/snapshots/*.pt \
        --output outputs/select [--folds 5] [--scenes british_museum ...] [--detector xfeat]

Each candidate (a weights file: training snapshots, ``best_weights.pt``, the shipped weights)
localizes the validation folds' queries (``dgcloc benchmark localization --split validation
--matcher dgcgnn --weights W``); the evaluation scenes are never run. The pick is the most
queries within (1 % of depth, 2°) among the poses that DGC-GNN's verification rule accepts,
summed over both solvers; ties go to fewer wrong accepted poses (the precision of accepted
poses), then to more queries within (1 %, 2°) among every pose. Pair AUC is not a criterion.
``--scenes`` narrows the validation scenes (a model trained on some of them is selected on the
others); evaluation scenes are refused. ``--detector xfeat`` localizes on XFeat keypoints
(``dgcgnn@xfeat``, with that run's verification rule).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dgcloc import benchmark, layout
from dgcloc.benchmark_records import THRESHOLDS, accepted, load_records, merge_folds, within
from dgcloc.benchmark_scenes import select_scenes
from dgcloc.errors import DgclocError
from dgcloc.verification import default_for


def score(records_path: Path, label: str = "dgcgnn") -> dict:
    """Counts pooled over the validation scenes and both solvers."""
    strict, loose = THRESHOLDS
    runs = [r for r in merge_folds(load_records(records_path)) if r.matcher == label]
    rule = default_for(label)
    queries = [q for r in runs for q in r.queries]
    verified = [q for q in queries if accepted(q, rule)]
    return {"queries": len(queries),
            "verified_within": sum(within(q, strict) for q in verified),
            "verified_wrong": sum(not within(q, loose) for q in verified),
            "accepted": len(verified),
            "every_within": sum(within(q, strict) for q in queries)}


def main(candidates: list[Path], output: Path, folds: int, shared: Path | None,
         scenes: tuple[str, ...] = (), detector: str = "sift") -> Path:
    chosen = select_scenes(scenes, "validation")
    if len(chosen) < len(scenes) or not chosen:
        raise DgclocError("selection runs on validation scenes only; "
                          f"{', '.join(s.name for s in select_scenes(scenes, 'evaluation'))} "
                          "are evaluation scenes")
    label = "dgcgnn" if detector == "sift" else f"dgcgnn@{detector}"
    scores = {}
    for i, weights in enumerate(candidates):
        name = f"{i:02d}-{weights.stem}"
        benchmark.main(shared or layout.shared_folder(), output / name, scene_names=scenes,
                       split="validation",
                       matcher_names=(label,), matcher_options={label: {"weights": weights}},
                       folds=folds, scene_cache=output / "scenes")
        scores[str(weights)] = score(output / name / "records.json", label)
    best = max(scores, key=lambda w: (scores[w]["verified_within"], -scores[w]["verified_wrong"],
                                      scores[w]["every_within"]))
    for w, s in scores.items():
        print(f"{'*' if w == best else ' '} {w}: verified {s['verified_within']} within "
              f"(1 %, 2°), {s['verified_wrong']} wrong of {s['accepted']} accepted; every pose "
              f"{s['every_within']}/{s['queries']}")
    path = output / "selection.json"
    path.write_text(json.dumps({"chosen": best, "folds": folds, "matcher": label,
                                "scenes": [s.name for s in chosen], "scores": scores}, indent=1))
    return path


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("weights", type=Path, nargs="+", help="candidate weights files")
    parser.add_argument("--output", type=Path, default=Path("outputs/select"))
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--shared", type=Path, default=None)
    parser.add_argument("--scenes", nargs="*", default=(),
                        help="validation scenes to select on (default: all of them)")
    parser.add_argument("--detector", default="sift", help="keypoints: sift | xfeat")
    args = parser.parse_args()
    main(args.weights, args.output, args.folds, args.shared, tuple(args.scenes), args.detector)
