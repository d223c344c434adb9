"""Choose the verification defaults and fit the pose confidence on the validation scenes only.

    python pipelines/localization_benchmark/tune_verification.py \
        outputs/benchmark-val/records.json --evaluation outputs/benchmark-eval/records.json \
        --output docs/localization_benchmark/rules

Several records files may be given; a query result found in two of them counts once. Runs are
grouped by their label (``lighterglue+i3`` is its own group, so LighterGlue's cost variants get
rules of their own), except that scene-adapted weights (``dgcgnn+adapt5min``, …) pool as
``dgcgnn+adapt``. Per group:

* **no wrong pose on validation** (every estimate within (5 %, 10°)): the rule is the shared
  floor (``verification.FLOOR``), not the grid's loosest corner;
* otherwise, among the grid's rules (inliers x coverage x rival ratio x how far apart the two
  PnP solvers put the camera, every one at least as strict as the floor) that accept no
  wrong pose with any solver *and stay clean when every threshold moves 20 % toward loose*, the
  one with the most recall at (1 % of depth, 2°), mean over the solvers; a tie goes to the
  strictest (more inliers, then more coverage, then a smaller rival ratio). Where no clean rule
  keeps the 20 %, the same among the clean rules that keep the largest margin any of them does;
* **leave-one-scene-out**: the same choice on all validation scenes but one, scored on the one
  left out; the wrong poses it accepts there, summed over the scenes and solvers, are the
  cross-validated false accepts reported beside the rule. Where the 20 % margin leaves any, the
  margin grows (35 %, then 50 %) until none is left, and the rule is chosen with that margin
  (a false accept that remains at 50 % is reported, not hidden).

The confidence (``dgcloc/confidence.py``) is a logistic model fitted on every estimated pose of
every group and solver of the validation scenes. With ``--evaluation``, the chosen rules and
the confidence are only *reported* on those records: wrong poses accepted, and the
reliability plot (the fraction of right poses per confidence bin).
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dgcloc import confidence
from dgcloc.benchmark_records import (
    PRECISION_THRESHOLD,
    THRESHOLDS,
    RunRecord,
    load_records,
    merge_folds,
    within,
)
from dgcloc.benchmark_scenes import SCENES
from dgcloc.io.atomic import write_text_atomic
from dgcloc.verification import ADAPTED, FLOOR, Verification, VerifyConfig, rule_family

MIN_INLIERS = (12, 16, 20, 25, 30, 40, 50, 60, 80, 100, 150, 200, 300)
MIN_COVERAGE = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4)
MAX_RIVAL_RATIO = (0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2)
# the other solver's camera, as a fraction of the inlier depth; None: not tested
MAX_SOLVER_APART = (None, 0.05, 0.02, 0.01, 0.005)
# A chosen rule stays clean with every threshold this much looser: 20 % first, more where
# leave-one-scene-out still finds a false accept with it.
MARGINS = (0.2, 0.35, 0.5)
TOLERANCES = (0.0, 0.05, 0.1, *MARGINS)  # margins a clean rule is scored by when none keeps 20 %
RECALL = THRESHOLDS[0]  # (1 % of depth, 2°)


def grid() -> list[VerifyConfig]:
    """Every rule of the grid, each at least as strict as the floor."""
    return [VerifyConfig(min_inliers=i, min_coverage=c, max_rival_ratio=r,
                         max_solver_apart=a).at_least(FLOOR)
            for i, c, r, a in itertools.product(MIN_INLIERS, MIN_COVERAGE, MAX_RIVAL_RATIO,
                                                MAX_SOLVER_APART)]


def group_of(label: str) -> str:
    """The group a run's rule is chosen for: its label, adapted weights pooled."""
    return rule_family(label) if ADAPTED in label else label


@dataclass
class Poses:
    """The queries of one group's runs as arrays, for scoring many rules at once."""

    scene: np.ndarray  # scene name per query
    solver: np.ndarray
    estimated: np.ndarray
    inliers: np.ndarray
    inlier_ratio: np.ndarray
    coverage: np.ndarray
    support: np.ndarray
    rival_ratio: np.ndarray
    solver_apart: np.ndarray
    right: np.ndarray  # within the precision threshold (5 %, 10°)
    recalled: np.ndarray  # within (1 %, 2°)
    seconds: np.ndarray  # the query's extraction, matching and PnP
    verifications: list[Verification | None]

    @classmethod
    def of(cls, runs: Sequence[RunRecord]) -> Poses:
        rows = [(r.scene, r.solver, q) for r in runs for q in r.queries]
        vs = [Verification(**q.verification) if q.estimated and q.verification else None
              for _, _, q in rows]
        empty = Verification(0, 0.0, 0.0, 0, 0)

        def column(get):
            return np.array([get(v or empty) for v in vs], float)

        return cls(
            scene=np.array([s for s, _, _ in rows], dtype=object),
            solver=np.array([s for _, s, _ in rows], dtype=object),
            estimated=np.array([v is not None for v in vs], bool),
            inliers=column(lambda v: v.num_inliers),
            inlier_ratio=column(lambda v: v.inlier_ratio),
            coverage=column(lambda v: v.coverage),
            support=column(lambda v: v.support_images),
            rival_ratio=column(lambda v: v.rival_ratio),
            solver_apart=column(lambda v: v.solver_apart),
            right=np.array([within(q, PRECISION_THRESHOLD) for _, _, q in rows], bool),
            recalled=np.array([within(q, RECALL) for _, _, q in rows], bool),
            seconds=np.array([q.time_s + (q.extract_s or 0.0) for _, _, q in rows], float),
            verifications=vs,
        )

    def accepted(self, rule: VerifyConfig) -> np.ndarray:
        """``benchmark_records.accepted`` of every query at once (the grid scores thousands of
        rules; the tests hold the two equal)."""
        if not rule.enabled:
            return self.estimated.copy()
        return (self.estimated & (self.inliers >= rule.min_inliers)
                & (self.inlier_ratio >= rule.min_inlier_ratio)
                & (self.coverage >= rule.min_coverage)
                & (self.support >= rule.min_support_images)
                & (self.rival_ratio <= rule.max_rival_ratio)
                & (self.solver_apart <= (np.inf if rule.max_solver_apart is None
                                         else rule.max_solver_apart)))

    def wrong(self, rule: VerifyConfig, where: np.ndarray | None = None) -> int:
        keep = self.accepted(rule) & ~self.right
        return int(np.sum(keep if where is None else keep & where))

    def recall(self, rule: VerifyConfig, where: np.ndarray | None = None) -> float:
        """Recall at (1 %, 2°) per solver, averaged over the solvers."""
        where = np.ones(len(self.scene), bool) if where is None else where
        hits = self.accepted(rule) & self.recalled
        values = [hits[where & (self.solver == s)].mean()
                  for s in np.unique(self.solver[where])]
        return float(np.mean(values)) if values else 0.0


def strictness(rule: VerifyConfig) -> tuple:
    apart = np.inf if rule.max_solver_apart is None else rule.max_solver_apart
    return rule.min_inliers, rule.min_coverage, -rule.max_rival_ratio, -apart


def choose(poses: Poses, scenes: Sequence[str], margin: float = MARGINS[0]) -> VerifyConfig:
    """The rule for ``scenes``: the floor when they hold no wrong estimate; else the grid rule
    with the most recall among those clean with ``margin``; failing that, among the clean
    rules that keep the largest margin any does; the strictest corner when none is clean."""
    where = np.isin(poses.scene, list(scenes))
    if poses.wrong(VerifyConfig(enabled=False), where) == 0:
        return FLOOR
    rules = grid()
    clean = [r for r in rules if poses.wrong(r, where) == 0]
    if not clean:
        return max(rules, key=strictness)
    kept = {r: max(m for m in TOLERANCES if poses.wrong(r.loosened(m), where) == 0)
            for r in clean}
    clean = [r for r in clean if kept[r] >= min(margin, max(kept.values()))]
    return max(clean, key=lambda r: (round(poses.recall(r, where), 9), strictness(r)))


@dataclass
class Choice:
    """A group's rule, its leave-one-scene-out check and what it costs on validation."""

    group: str
    rule: VerifyConfig
    margin: float
    cv_false_accepts: int
    cv_by_scene: dict[str, int]
    wrong_every_pose: int
    recall_every_pose: float
    recall_verified: float
    cv_recall: float  # the held-out scenes' recall under their fold's rule
    seconds_per_query: float


def leave_one_scene_out(poses: Poses, margin: float = MARGINS[0]) -> tuple[dict[str, int], float]:
    """Per validation scene, the wrong poses accepted there by the rule chosen without it;
    and the recall those held-out rules give, pooled over the scenes."""
    scenes = sorted(set(poses.scene))
    by_scene, hits = {}, np.zeros(len(poses.scene), bool)
    for held in scenes:
        rule = choose(poses, [s for s in scenes if s != held], margin)
        here = poses.scene == held
        by_scene[held] = poses.wrong(rule, here)
        hits |= here & poses.accepted(rule) & poses.recalled
    recall = [hits[poses.solver == s].mean() for s in np.unique(poses.solver)]
    return by_scene, float(np.mean(recall))


def tune(runs: Sequence[RunRecord]) -> list[Choice]:
    """A :class:`Choice` per group of the validation runs ``runs``: the smallest of
    :data:`MARGINS` whose leave-one-scene-out check accepts no wrong pose (else the largest),
    and the rule that margin gives on every validation scene."""
    choices = []
    for group in sorted({group_of(r.matcher) for r in runs}):
        poses = Poses.of([r for r in runs if group_of(r.matcher) == group])
        for margin in MARGINS:
            by_scene, cv_recall = leave_one_scene_out(poses, margin)
            if sum(by_scene.values()) == 0:
                break
        rule = choose(poses, sorted(set(poses.scene)), margin)
        every = VerifyConfig(enabled=False)
        choices.append(Choice(group, rule, margin, sum(by_scene.values()), by_scene,
                              poses.wrong(every), poses.recall(every), poses.recall(rule),
                              cv_recall, float(poses.seconds.mean())))
    return choices


def validation_runs(records_paths: Sequence[Path], split: str = "validation") -> list[RunRecord]:
    """The runs of ``split``'s scenes in every file; a query result found in two files (the
    same scene, matcher, solver, query and errors) counts once."""
    wanted = {s.name for s in SCENES if s.split == split}
    runs, seen = [], set()
    for path in records_paths:
        for r in merge_folds(load_records(path)):
            if r.scene not in wanted:
                continue
            keys = [(r.scene, r.matcher, r.solver, q.name, q.translation_rel, q.rotation_deg)
                    for q in r.queries]
            r.queries = [q for q, key in zip(r.queries, keys, strict=True) if key not in seen]
            seen.update(keys)
            if r.queries:
                runs.append(r)
    return runs


def fit_confidence(runs: Sequence[RunRecord]) -> confidence.ConfidenceModel:
    """The confidence model on every estimated pose of ``runs``."""
    poses = Poses.of(runs)
    estimated = [v for v in poses.verifications if v is not None]
    return confidence.fit(confidence.features(estimated), poses.right[poses.estimated])


def evaluate(choices: Sequence[Choice], runs: Sequence[RunRecord],
             model: confidence.ConfidenceModel) -> dict:
    """The chosen rules and the confidence on other records (reported, never tuned on)."""
    rules = {c.group: c.rule for c in choices}
    report = {}
    for group in sorted({group_of(r.matcher) for r in runs} & set(rules)):
        poses = Poses.of([r for r in runs if group_of(r.matcher) == group])
        every = VerifyConfig(enabled=False)
        report[group] = {"wrong_accepted": poses.wrong(rules[group]),
                         "wrong_every_pose": poses.wrong(every),
                         "recall_every_pose": poses.recall(every),
                         "recall_verified": poses.recall(rules[group])}
    poses = Poses.of(runs)
    estimated = [v for v in poses.verifications if v is not None]
    scores = model.predict(confidence.features(estimated))
    mean, fraction, counts = confidence.reliability(scores, poses.right[poses.estimated])
    report["reliability"] = {"mean_confidence": _finite(mean), "fraction_right": _finite(fraction),
                             "count": counts.tolist()}
    return report


def _finite(values: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(v), 4) for v in values]


def plot_reliability(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rel = report["reliability"]
    fig, ax = plt.subplots(figsize=(5, 4.5))
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfectly calibrated")
    points = [(m, f, n) for m, f, n in zip(rel["mean_confidence"], rel["fraction_right"],
                                            rel["count"], strict=True) if m is not None]
    ax.plot([p[0] for p in points], [p[1] for p in points], "o-", label="evaluation poses")
    for m, f, n in points:
        ax.annotate(str(n), (m, f), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.set(xlabel="confidence (mean per bin)", ylabel="fraction right (within 5 %, 10°)",
           xlim=(0, 1), ylim=(0, 1.02), title="Pose confidence, evaluation scenes")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(records: Sequence[Path], evaluation: Sequence[Path] = (),
         output: Path | None = None) -> dict:
    runs = validation_runs(records)
    print(f"validation scenes: {', '.join(sorted({r.scene for r in runs}))}")
    print(f"floor: {FLOOR.min_inliers} inliers, rival ratio ≤ {FLOOR.max_rival_ratio}")
    choices = tune(runs)
    for c in choices:
        print(f"{c.group:22s} {c.rule.min_inliers:3d} inliers, coverage {c.rule.min_coverage:.2f},"
              f" rival ≤ {c.rule.max_rival_ratio:.1f}, solvers apart ≤ "
              f"{'–' if c.rule.max_solver_apart is None else f'{c.rule.max_solver_apart:.1%}'}"
              f" (margin {c.margin:.0%})"
              f" | wrong (every pose) {c.wrong_every_pose:3d}"
              f" | cv false accepts {c.cv_false_accepts} | recall@1%,2° every "
              f"{c.recall_every_pose:.3f} → verified {c.recall_verified:.3f} (cv "
              f"{c.cv_recall:.3f}) | {c.seconds_per_query:.2f} s")
    model = fit_confidence(runs)
    print(f"confidence: bias {model.bias:.4f}, weights "
          + ", ".join(f"{n} {w:.4f}" for n, w in zip(confidence.FEATURES, model.weights,
                                                    strict=True)))
    result = {"floor": asdict(FLOOR), "margins": MARGINS,
              "choices": [{**asdict(c), "rule": asdict(c.rule)} for c in choices],
              "confidence": asdict(model)}
    if evaluation:
        report = evaluate(choices, validation_runs(evaluation, "evaluation"), model)
        for group, row in report.items():
            if group != "reliability":
                print(f"evaluation {group:22s} wrong accepted {row['wrong_accepted']} "
                      f"(every pose {row['wrong_every_pose']}), recall@1%,2° "
                      f"{row['recall_every_pose']:.3f} → {row['recall_verified']:.3f}")
        result["evaluation"] = report
        if output is not None:
            Path(output).mkdir(parents=True, exist_ok=True)
            plot_reliability(report, Path(output) / "reliability.png")
    if output is not None:
        Path(output).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(output) / "rules.json", json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", type=Path, nargs="+",
                        help="records.json of `dgcloc benchmark localization` (validation)")
    parser.add_argument("--evaluation", type=Path, nargs="*", default=(),
                        help="records of the evaluation scenes: reported only")
    parser.add_argument("--output", type=Path, help="folder for rules.json and reliability.png")
    args = parser.parse_args()
    main(args.records, args.evaluation, args.output)
