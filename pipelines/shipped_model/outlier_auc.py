"""Pair AUC of DGC-GNN weights on the held-out real pairs, by outlier ratio.

    python pipelines/shipped_model/outlier_auc.py W1.pt [W2.pt ...] --data DATA --output OUT.json

The pairs of docs/model_card.md's branch tables: all british_museum query–db pairs (the
validation scene no training set contains; up to 10 db images per query, k = 1) and the SfM
pairs of the bundled Sacré-Cœur photos (their reference model, up to 5 db images per query).
Each is scored with at most 50 % and 80 % outliers per side and unfiltered: 1024 query
keypoints against the points one db image sees, the localization setting. A diagnostic for
comparing weights; the choice among them is made by localization
(select_by_localization.py).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path

from dgcloc import demo, evaluate_matching
from dgcloc.model import load_matcher
from dgcloc.sfm import reconstruct
from dgcloc.training.cache import main as build_cache
from dgcloc.training.cache_format import read_samples
from dgcloc.training.samples import MatchingSample
from dgcloc.training.sfm_samples import SfmSampleConfig, SfmScene, SfmSource

SHARED = Path(__file__).resolve().parents[3] / "shared"
VAL_SET = "vggsfm_british_museum"  # held out: never trained on (build_data.py)
RATES = (0.5, 0.8, 1.0)


def real_pairs(data: Path, work: Path) -> dict[str, list[MatchingSample]]:
    """The two held-out real pair sets, built once into ``data`` / ``work`` and reused."""
    all_bm = data / "british_museum_all_pairs.h5"
    if not all_bm.exists():
        build_cache("sfm", all_bm, seed=0, images=[SHARED / "data/train" / VAL_SET / "images"],
                    db_per_query=10, min_partners=1, work_dir=data / "val_sfm-sfm",
                    progress=False)
    model = reconstruct(demo.DEMO_IMAGES, work / "sacre_coeur_sfm")
    source = SfmSource([SfmScene.from_colmap(model, demo.DEMO_IMAGES)],
                       SfmSampleConfig(min_partners=1, db_per_query=5))
    return {"british_museum SfM pairs": read_samples(all_bm),
            "Sacré-Cœur SfM pairs": [x for i in range(len(source))
                                     if (x := source.sample(i, 0)) is not None]}


def by_outlier_rate(fns: Mapping[str, evaluate_matching.MatchFn],
                    real: Mapping[str, list[MatchingSample]]) -> dict[str, dict]:
    """``{"<set>, ≤<rate> outliers": {"table": markdown, "rows": [...]}}`` for every matcher."""
    results = {}
    for label, pairs in real.items():
        for rate in RATES:
            controlled = evaluate_matching.with_outlier_rate(pairs, rate)
            rows = [evaluate_matching.evaluate(m, controlled, fn) for m, fn in fns.items()]
            results[f"{label}, ≤{rate:.0%} outliers"] = {
                "table": evaluate_matching.markdown_table(rows),
                "rows": [r.to_dict() for r in rows],
            }
    return results


def main(weights: list[Path], data: Path, output: Path) -> dict[str, dict[str, float]]:
    """AUC@10 per weights file and set; the full rows go to ``output``."""
    real = real_pairs(data, output.parent)
    fns = {str(w): evaluate_matching.dgcgnn(load_matcher(w)) for w in weights}
    results = by_outlier_rate(fns, real)
    output.write_text(json.dumps(results, indent=1))
    auc10 = {str(w): {s: next(r["auc"]["@10px"] for r in res["rows"] if r["name"] == str(w))
                      for s, res in results.items()} for w in weights}
    for w, row in auc10.items():
        print(w)
        for s, v in row.items():
            print(f"  {s}: AUC@10 {v:.1f}")
    return auc10


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("weights", type=Path, nargs="+", help="weights files to compare")
    parser.add_argument("--data", type=Path, default=Path("outputs/shipped_model/data"),
                        help="the data folder of build_data.py (val_sfm-sfm is reused)")
    parser.add_argument("--output", type=Path, default=Path("outputs/outlier_auc.json"))
    args = parser.parse_args()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    main(args.weights, args.data, args.output)
