"""Choose the verification defaults on the benchmark's validation scenes only.

    python pipelines/localization_benchmark/tune_verification.py outputs/benchmark/records.json

Several records files may be given (e.g. the benchmark's and those of tune_adaptation.py); a
run found in two of them counts once. Scene-adapted weights (``dgcgnn+adapt5min``,
``…30steps``, every recipe) are pooled as one family, ``dgcgnn+adapt``, with a rule of its own.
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
from dgcloc.verification import VerifyConfig, default_for, rule_family

MIN_INLIERS = (4, 8, 12, 16, 20, 25, 30, 40, 50, 60, 80)
MIN_COVERAGE = (0.0, 0.05, 0.1, 0.15, 0.2)
MAX_RIVAL_RATIO = (1.0, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3)


def validation_runs(records_paths: list[Path]) -> list:
    """The validation scenes' runs of every file; a query result found in two files (the same
    scene, matcher, solver, query and errors: e.g. the zero-shot runs every file holds)
    counts once."""
    validation = {s.name for s in SCENES if s.split == "validation"}
    runs, seen = [], set()
    for path in records_paths:
        for r in merge_folds(load_records(path)):
            if r.scene not in validation:
                continue
            keys = [(r.scene, r.matcher, r.solver, q.name, q.translation_rel, q.rotation_deg)
                    for q in r.queries]
            r.queries = [q for q, key in zip(r.queries, keys, strict=True) if key not in seen]
            seen.update(keys)
            if r.queries:
                runs.append(r)
    return runs


def main(records_paths: list[Path]) -> dict[str, VerifyConfig]:
    runs = validation_runs(records_paths)
    print(f"validation scenes: {', '.join(sorted({r.scene for r in runs}))}")
    chosen = {}
    for matcher in sorted({rule_family(r.matcher) for r in runs}):
        mine = [r for r in runs if rule_family(r.matcher) == matcher]
        groups = {solver: [r for r in mine if r.solver == solver]
                  for solver in sorted({r.solver for r in mine})}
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
                print(f"  {r.scene:15s} {r.matcher:22s} {solver:8s} accepted "
                      f"{s['accepted']}/{s['queries']} recall@1%,2° {s['recall@0.01,2']:.2f} "
                      f"wrong {s['wrong_accepted']}")
    return chosen


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", type=Path, nargs="+",
                        help="records.json of `dgcloc benchmark` (or of tune_adaptation.py)")
    main(parser.parse_args().records)
