"""One report from benchmark runs sharded by hand (e.g. two processes over the scenes).

    python pipelines/localization_benchmark/report_shards.py outputs/benchmark \
        outputs/benchmark-val-a outputs/benchmark-val-b outputs/benchmark-eval

Each shard is the ``--output`` of a ``dgcloc benchmark localization`` run over other scenes;
their ``records.json`` are joined (a scene × matcher × solver found in two shards is refused,
since it would count twice) and written as one ``records.json`` with the tables and plots.
``--matcher`` keeps only those runs; ``--rename OLD=NEW`` relabels runs made before a default
changed (``lighterglue+i3=lighterglue``: the settings that are now LighterGlue's default).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dgcloc.benchmark_records import load_records, merge_folds, save_records
from dgcloc.benchmark_report import write_report
from dgcloc.errors import DgclocError


def main(output: Path, shards: list[Path], matchers: list[str] | None = None,
         renames: dict[str, str] | None = None) -> Path:
    records, owner = [], {}
    for shard in shards:
        for r in load_records(shard / "records.json"):
            r.matcher = (renames or {}).get(r.matcher, r.matcher)
            if matchers and r.matcher not in matchers:
                continue
            key = (r.scene, r.matcher, r.solver)
            if owner.setdefault(key, shard) != shard:
                raise DgclocError(f"{key} is in both {owner[key]} and {shard}", shard)
            records.append(r)
    output.mkdir(parents=True, exist_ok=True)
    save_records(output / "records.json", records)
    return write_report(merge_folds(records), output)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("output", type=Path)
    parser.add_argument("shards", type=Path, nargs="+")
    parser.add_argument("--matcher", action="append", default=[], help="keep only these runs")
    parser.add_argument("--rename", action="append", default=[], metavar="OLD=NEW")
    args = parser.parse_args()
    bad = [r for r in args.rename if r.count("=") != 1]
    if bad:
        parser.error(f"--rename takes OLD=NEW, got {bad[0]!r}")
    print(main(args.output, args.shards, args.matcher,
               dict(r.split("=") for r in args.rename)))
