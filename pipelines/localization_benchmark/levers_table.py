"""The table of DGC-GNN's levers (docs/localization_benchmark.md): one row per benchmark label,
on the validation scenes only, with both solvers.

    python pipelines/localization_benchmark/levers_table.py \
        outputs/dgcgnn-levers-val/records.json outputs/dgcgnn-levers-val-guided/records.json

Per label and solver: recall of every pose at (1 % of depth, 2°) and (5 %, 10°); recall at
(1 %, 2°) of the poses that verification accepts, each scene scored with the rule chosen
without it (``tune_verification.leave_one_scene_out``: the label's own rule, so a setting is
not judged by a rule tuned on another's poses); the wrong poses those held-out rules accept;
and the mean seconds per query (matching, PnP and verification; extraction and adaptation
apart).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dgcloc.benchmark_records import THRESHOLDS, RunRecord, within
from dgcloc.verification import default_for

sys.path.insert(0, str(Path(__file__).parent))  # the sibling script, run from anywhere
from tune_verification import MARGINS, Poses, choose, group_of, validation_runs  # noqa: E402

SOLVERS = ("opencv", "pycolmap")


@dataclass(frozen=True)
class LeverRow:
    label: str
    solver: str
    queries: int
    recall_every: tuple[float, float]  # at THRESHOLDS[0] and THRESHOLDS[1]
    recall_verified: float  # at THRESHOLDS[0], held-out rules
    wrong_accepted: int  # by the held-out rules
    seconds_per_query: float


def held_out_accepted(poses: Poses, margin: float = MARGINS[0]) -> np.ndarray:
    """Per query, whether the rule chosen on the other validation scenes accepts it."""
    scenes = sorted(set(poses.scene))
    accepted = np.zeros(len(poses.scene), bool)
    for held in scenes:
        here = poses.scene == held
        accepted |= here & poses.accepted(choose(poses, [s for s in scenes if s != held], margin))
    return accepted


def lever_rows(runs: Sequence[RunRecord], shipped_rules: bool = False) -> list[LeverRow]:
    """One row per label and solver; ``shipped_rules``: verified with each label's default rule
    (``verification.default_for``) instead of held-out rules (too few scenes to hold one out)."""
    rows = []
    for label in sorted({group_of(r.matcher) for r in runs}):
        group = [r for r in runs if group_of(r.matcher) == label]
        poses = Poses.of(group)
        if shipped_rules:
            accepted = poses.accepted(default_for(label))
        # the smallest margin whose held-out rules accept no wrong pose, as tune() picks it
        for margin in () if shipped_rules else MARGINS:
            accepted = held_out_accepted(poses, margin)
            if not np.any(accepted & ~poses.right):
                break
        times = np.array([q.time_s for r in group for q in r.queries], float)
        loose = np.array([within(q, THRESHOLDS[1]) for r in group for q in r.queries], bool)
        for solver in SOLVERS:
            at = poses.solver == solver
            if not np.any(at):
                continue
            rows.append(LeverRow(
                label, solver, int(at.sum()),
                (float(poses.recalled[at].mean()), float(loose[at].mean())),
                float((accepted & poses.recalled)[at].mean()),
                int((accepted & ~poses.right)[at].sum()), float(times[at].mean())))
    return rows


def common_queries(runs: Sequence[RunRecord]) -> list[RunRecord]:
    """The runs restricted to the (scene, query) pairs every label has, so that rows compare
    the same queries (a variant run on some folds only is compared on those)."""
    by_label: dict[str, set] = {}
    for r in runs:
        by_label.setdefault(group_of(r.matcher), set()).update((r.scene, q.name) for q in r.queries)
    shared = set.intersection(*by_label.values()) if by_label else set()
    for r in runs:
        r.queries = [q for q in r.queries if (r.scene, q.name) in shared]
    return [r for r in runs if r.queries]


def markdown(rows: Sequence[LeverRow], rule: str = "held-out rule") -> str:
    (t1, r1), (t5, r5) = THRESHOLDS[0], THRESHOLDS[1]
    lines = [f"| label | solver | queries | every pose ({t1:.0%}, {r1:g}°) | every pose "
             f"({t5:.0%}, {r5:g}°) | verified ({t1:.0%}, {r1:g}°), {rule} | wrong "
             "accepted | s / query |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.label} | {r.solver} | {r.queries} | {r.recall_every[0]:.1%} | "
                     f"{r.recall_every[1]:.1%} | {r.recall_verified:.1%} | {r.wrong_accepted} | "
                     f"{r.seconds_per_query:.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", type=Path, nargs="+", help="benchmark records.json files")
    parser.add_argument("--label", action="append", default=[], help="only these labels")
    parser.add_argument("--shipped-rules", action="store_true",
                        help="verify with each label's default rule, not held-out rules")
    args = parser.parse_args()
    runs = validation_runs(args.records)
    if args.label:
        runs = [r for r in runs if group_of(r.matcher) in args.label]
    runs = common_queries(runs)
    print(f"validation scenes: {', '.join(sorted({r.scene for r in runs}))}; the queries every "
          "label has")
    print(markdown(lever_rows(runs, args.shipped_rules),
                   "shipped rule" if args.shipped_rules else "held-out rule"))


if __name__ == "__main__":
    main()
