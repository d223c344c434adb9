"""DGC-GNN's inference settings on the localization benchmark (the levers that need no training).

    python pipelines/localization_benchmark/dgcgnn_levers.py --split validation \
        --output outputs/dgcgnn-levers-val [--folds 5]
    python pipelines/localization_benchmark/guided_pass.py outputs/dgcgnn-levers-val \
        --matcher dgcgnn --output outputs/dgcgnn-levers-val-guided

Each variant is a benchmark label with its matcher options: merge after match (each retrieved
image on its own, today's default) or before (one pooled point set, as in training) over the
first k retrieved images, and the query's strongest N keypoints. ``guided_pass.py`` adds the
pose-guided second pass to any of them. The choice is made on the validation split only
(``tune_verification.py`` scores every label with its own rule); the evaluation split is
reported.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dgcloc import benchmark
from dgcloc.layout import shared_folder

VARIANTS = {
    **{f"dgcgnn+after{k}": {"max_db_images": k} for k in (1, 3, 5)},
    **{f"dgcgnn+before{k}": {"merge": "before", "max_db_images": k} for k in (3, 5, 10)},
    **{f"dgcgnn+q{n}": {"max_query_keypoints": n} for n in (256, 512)},
}
BASELINES = ("sift-nn", "dgcgnn")  # dgcgnn: merge after match over all 10 retrieved images


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", default="validation",
                        choices=("validation", "evaluation", "all"))
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--folds", type=int, default=benchmark.QUERY_EVERY)
    parser.add_argument("--scene", action="append", default=[], help="only these scenes")
    parser.add_argument("--scene-cache", type=Path, help="default OUTPUT/scenes")
    args = parser.parse_args()
    benchmark.main(shared_folder(), args.output, scene_names=args.scene, split=args.split,
                   matcher_names=[*BASELINES, *VARIANTS], matcher_options=VARIANTS,
                   folds=args.folds, progress=False, scene_cache=args.scene_cache)


if __name__ == "__main__":
    main()
