"""Whether two localization benchmark runs give the same records, timings apart.

    python pipelines/localization_benchmark/compare_records.py BEFORE/records.json \
        AFTER/records.json [--scene et --scene kermit]

For a change that must not change behaviour (a refactor): run the same benchmark command on
both commits and compare. Each (scene, matcher, solver, query) must have the same estimate,
errors, verification statistics and match count; the times (``time_s``, ``extract_s``) are
the machine's and are not compared. Exit code 1 and the first differences when they differ.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from dgcloc.benchmark_records import load_records, merge_folds

UNCOMPARED = ("time_s", "extract_s")


def keyed(path: Path, scenes: set[str]) -> dict[tuple, dict]:
    out = {}
    for run in merge_folds(load_records(path)):
        if scenes and run.scene not in scenes:
            continue
        for q in run.queries:
            record = {k: v for k, v in asdict(q).items() if k not in UNCOMPARED}
            out[(run.scene, run.matcher, run.solver, q.name)] = record
    return out


def differences(before: dict, after: dict) -> list[str]:
    lines = [f"only in {side}: {key}" for side, a, b in (("before", before, after),
                                                        ("after", after, before))
             for key in sorted(set(a) - set(b))]
    for key in sorted(set(before) & set(after)):
        if before[key] != after[key]:
            changed = {k: (before[key][k], after[key][k]) for k in before[key]
                       if before[key][k] != after[key].get(k)}
            lines.append(f"{key}: {changed}")
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--scene", action="append", default=[], help="only these scenes")
    args = parser.parse_args()
    before, after = keyed(args.before, set(args.scene)), keyed(args.after, set(args.scene))
    found = differences(before, after)
    print(f"{len(before)} query records before, {len(after)} after; "
          f"{len(found)} difference(s)")
    for line in found[:20]:
        print(" ", line)
    sys.exit(1 if found else 0)
