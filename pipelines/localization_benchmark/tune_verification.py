"""Choose the verification defaults on the benchmark's validation scenes only.

    python pipelines/localization_benchmark/tune_verification.py outputs/benchmark/records.json

For every rule on a grid (fewest inliers × least image coverage × largest rival-pose ratio),
it scores the runs of the
validation scenes (the registry in dgcloc/benchmark.py says which; evaluation scenes are
dropped before anything is computed): how many wrong poses are accepted and the recall at
(1 % of depth, 2°), for each matcher × solver. Per matcher, the chosen rule keeps the most
recall while accepting no wrong pose with either solver (precision 1.0). Several rules often tie
on that recall: then the current default (dgcloc/verification.py DEFAULTS) stays if it is one
of them (a default changes only when the validation scenes prefer another rule), else the
loosest of them is taken.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

from dgcloc.benchmark import SCENES, load_records, merge_folds, summarize
from dgcloc.benchmark_report import pooled
from dgcloc.verification import VerifyConfig, default_for

MIN_INLIERS = (4, 8, 12, 16, 20, 25, 30, 40, 50, 60, 80)
MIN_COVERAGE = (0.0, 0.05, 0.1, 0.15, 0.2)
MAX_RIVAL_RATIO = (1.0, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3)


def main(records_path: Path) -> dict[str, VerifyConfig]:
    validation = {s.name for s in SCENES if s.split == "validation"}
    runs = [r for r in merge_folds(load_records(records_path)) if r.scene in validation]
    print(f"validation scenes: {', '.join(sorted({r.scene for r in runs}))}")
    chosen = {}
    for matcher in sorted({r.matcher for r in runs}):
        groups = {solver: [r for r in runs if (r.matcher, r.solver) == (matcher, solver)]
                  for solver in sorted({r.solver for r in runs if r.matcher == matcher})}
        current, best = default_for(matcher), None
        for inliers, cov, rival in itertools.product(MIN_INLIERS, MIN_COVERAGE, MAX_RIVAL_RATIO):
            rule = VerifyConfig(min_inliers=inliers, min_coverage=cov, max_rival_ratio=rival)
            scores = [pooled(g, rule) for g in groups.values()]
            wrong = sum(s["wrong_accepted"] for s in scores)
            recall = sum(s["recall@0.01,2"] for s in scores) / len(scores)
            if wrong == 0 and (best is None or recall > best[0] + 1e-9
                               or (recall > best[0] - 1e-9 and rule == current)):
                best = (recall, rule)
        every = [pooled(g, VerifyConfig(enabled=False)) for g in groups.values()]
        line = ", ".join(f"{solver}: recall@1%,2° {s['recall@0.01,2']:.3f}, wrong "
                         f"{s['wrong_accepted']}" for solver, s in zip(groups, every, strict=True))
        print(f"{matcher}, every pose: {line}")
        if best is None:
            print(f"{matcher}: no rule on the grid accepts zero wrong poses")
            continue
        rule = best[1]
        chosen[matcher] = rule
        print(f"{matcher}: min_inliers {rule.min_inliers}, min_coverage {rule.min_coverage}, "
              f"max_rival_ratio {rule.max_rival_ratio} (mean recall@1%,2° {best[0]:.3f})")
        for solver, group in groups.items():
            for r in group:
                s = summarize(r, rule)
                print(f"  {r.scene:15s} {solver:8s} accepted {s['accepted']}/{s['queries']} "
                      f"recall@1%,2° {s['recall@0.01,2']:.2f} wrong {s['wrong_accepted']}")
    return chosen


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", type=Path, help="records.json of `dgcloc benchmark`")
    main(parser.parse_args().records)
