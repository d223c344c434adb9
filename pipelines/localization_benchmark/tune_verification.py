"""Choose the verification defaults on the benchmark's validation scenes only.

    python pipelines/localization_benchmark/tune_verification.py outputs/benchmark/records.json

For every rule on a grid (fewest inliers × least image coverage × largest rival-pose ratio),
it scores the runs of the
validation scenes (the registry in dgcloc/benchmark.py says which; evaluation scenes are
dropped before anything is computed): how many wrong poses are accepted and the recall at
(1 % of depth, 2°), for each matcher × solver. The chosen rule is the loosest one that accepts
no wrong pose in any run, i.e. the one that keeps the most recall at precision 1.0.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

from dgcloc.benchmark import SCENES, load_records, merge_folds, summarize
from dgcloc.benchmark_report import pooled
from dgcloc.verification import VerifyConfig

MIN_INLIERS = (4, 8, 12, 16, 20, 25, 30, 40, 50, 60, 80)
MIN_COVERAGE = (0.0, 0.05, 0.1, 0.15, 0.2)
MAX_RIVAL_RATIO = (1.0, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3)


def main(records_path: Path) -> VerifyConfig:
    validation = {s.name for s in SCENES if s.split == "validation"}
    runs = [r for r in merge_folds(load_records(records_path)) if r.scene in validation]
    keys = sorted({(r.matcher, r.solver) for r in runs})
    groups = {k: [r for r in runs if (r.matcher, r.solver) == k] for k in keys}
    print(f"validation scenes: {', '.join(sorted({r.scene for r in runs}))}; "
          f"{sum(len(r.queries) for r in groups[keys[0]])} queries per run")
    every = {k: pooled(g, VerifyConfig(enabled=False)) for k, g in groups.items()}
    for k, s in every.items():
        print(f"  every pose  {k[0]:8s} {k[1]:8s} recall@1%,2° {s['recall@0.01,2']:.3f}  "
              f"wrong accepted {s['wrong_accepted']}")
    best = None
    for inliers, cov, rival in itertools.product(MIN_INLIERS, MIN_COVERAGE, MAX_RIVAL_RATIO):
        rule = VerifyConfig(min_inliers=inliers, min_coverage=cov, max_rival_ratio=rival)
        scores = {k: pooled(g, rule) for k, g in groups.items()}
        wrong = sum(s["wrong_accepted"] for s in scores.values())
        recall = sum(s["recall@0.01,2"] for s in scores.values()) / len(scores)
        drops = {k: every[k]["recall@0.01,2"] - s["recall@0.01,2"] for k, s in scores.items()}
        print(f"min_inliers {inliers:3d} min_coverage {cov:.2f} max_rival_ratio {rival:.1f}: "
              f"wrong accepted {wrong:2d}, mean recall@1%,2° {recall:.3f}, "
              f"largest drop {max(drops.values()):.3f}")
        if wrong == 0 and (best is None or recall > best[0] + 1e-9):
            best = (recall, rule)
    if best is None:
        print("no rule on the grid accepts zero wrong poses")
        return VerifyConfig()
    rule = best[1]
    print(f"chosen: min_inliers {rule.min_inliers}, min_coverage {rule.min_coverage}, "
          f"max_rival_ratio {rule.max_rival_ratio} (mean recall@1%,2° {best[0]:.3f}, "
          "no wrong pose accepted)")
    for k, g in groups.items():
        for r in g:
            s = summarize(r, rule)
            print(f"  {r.scene:15s} {k[0]:8s} {k[1]:8s} accepted {s['accepted']}/{s['queries']}"
                  f" recall@1%,2° {s['recall@0.01,2']:.2f} wrong {s['wrong_accepted']}")
    return rule


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", type=Path, help="records.json of `dgcloc benchmark`")
    main(parser.parse_args().records)
