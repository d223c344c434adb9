"""The verification tuning script (pipelines/localization_benchmark/tune_verification.py) on
hand-made records: leave-one-scene-out counts, the margin, the floor for a clean matcher."""

import importlib.util
import sys
from pathlib import Path

import pytest

from dgcloc.benchmark_records import QueryRecord, RunRecord
from dgcloc.verification import FLOOR, VerifyConfig

SCRIPT = Path(__file__).resolve().parents[1] / "pipelines" / "localization_benchmark" \
    / "tune_verification.py"


@pytest.fixture(scope="module")
def tune():
    spec = importlib.util.spec_from_file_location("tune_verification", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses resolve their annotations there
    spec.loader.exec_module(module)
    return module


def pose(name, right, inliers, rival=0):
    """A query whose estimate is right (0.1 % of depth, 0.1°) or wrong (50 %, 40°)."""
    t, r = (0.001, 0.1) if right else (0.5, 40.0)
    v = {"num_inliers": inliers, "inlier_ratio": 0.5, "coverage": 0.3, "support_images": 3,
         "rival_inliers": rival}
    return QueryRecord(name, True, t, r, v, 2 * inliers, 0.1)


def run(scene, queries, matcher="dgcgnn", solver="opencv"):
    return RunRecord(scene, "validation", matcher, solver, 1.0, queries)


def test_leave_one_scene_out_matches_a_hand_count(tune):
    """Three scenes, inlier counts only (no rivals). Fitted on all three, the wrongest pose has
    45 inliers, and with the 20 % margin 50 is not clean (it loosens to 40), so the rule is 60
    (48). Leaving each scene out, by hand:
    * out a: b and c's wrongest has 35: 50 is clean with its margin (40), and 60 keeps the same
      recall (b's 70), so the tie goes to the stricter 60; a's wrong 45 is refused; recalled
      in a: 60, 90 → 2 of 4;
    * out b: a and c's wrongest has 45 → 60; b's wrong 35 refused; recalled in b: 70 → 1 of 3;
    * out c: a and b: 45 → 60; c's wrong 20 refused; recalled in c: none of 25, 40 → 0 of 3.
    Cross-validated false accepts: 0; cross-validated recall 3 / 10."""
    runs = [run("a", [pose("a1", True, 60), pose("a2", True, 90), pose("a3", True, 14),
                      pose("a4", False, 45)]),
            run("b", [pose("b1", True, 70), pose("b2", False, 35), pose("b3", True, 13)]),
            run("c", [pose("c1", True, 25), pose("c2", True, 40), pose("c3", False, 20)])]
    poses = tune.Poses.of(runs)
    assert tune.choose(poses, ["a", "b", "c"]).min_inliers == 60
    by_scene, recall = tune.leave_one_scene_out(poses)
    assert by_scene == {"a": 0, "b": 0, "c": 0} and recall == pytest.approx(3 / 10)
    assert tune.choose(poses, ["b", "c"]).min_inliers == 60
    assert tune.choose(poses, ["a", "c"]).min_inliers == 60
    # c alone: its wrong 20 makes 30 the loosest clean rule with the margin (25 loosens to
    # 20); 40 still keeps c's pose of 40 inliers, so the tie goes to 40
    assert tune.choose(poses, ["c"]).min_inliers == 40


def test_leave_one_scene_out_counts_what_the_held_out_scene_would_accept(tune):
    """Scene a alone holds the wrong pose of 70 inliers: without it, the other scenes' rule is
    the floor's 12 inliers, which accepts a's wrong pose: one cross-validated false accept."""
    runs = [run("a", [pose("a1", True, 90), pose("a2", False, 70)]),
            run("b", [pose("b1", True, 30), pose("b2", True, 15)])]
    (choice,) = tune.tune(runs)
    assert choice.cv_by_scene == {"a": 1, "b": 0} and choice.cv_false_accepts == 1
    assert choice.rule.min_inliers == max(tune.MIN_INLIERS) and choice.wrong_every_pose == 1
    assert choice.margin == tune.MARGINS[-1]  # no margin helps: the false accept is reported


def test_a_matcher_without_wrong_poses_gets_the_floor(tune):
    runs = [run("a", [pose("a1", True, 5), pose("a2", True, 40)], matcher="sift-nn"),
            run("b", [pose("b1", True, 8)], matcher="sift-nn")]
    (choice,) = tune.tune(runs)
    assert choice.rule == FLOOR and choice.cv_false_accepts == 0
    assert choice.recall_every_pose == pytest.approx(1.0)
    assert choice.recall_verified == pytest.approx(1 / 3)  # 5 and 8 inliers are under it


def test_the_margin_and_the_rival_test(tune):
    """A wrong pose of 48 inliers with a rival of 0.75 of them: 50 inliers would be clean but
    not with the margin (50 → 40 accepts it); the rival test at 0.6 is clean with its margin
    (0.72 < 0.75) and keeps the right pose of 20 inliers."""
    runs = [run("a", [pose("a1", True, 20, rival=4), pose("a2", False, 48, rival=36)])]
    rule = tune.choose(tune.Poses.of(runs), ["a"])
    assert rule.min_inliers < 48 and rule.max_rival_ratio <= 0.6
    assert rule.max_rival_ratio * 1.2 < 0.75 and rule.min_inliers <= 20


def test_groups_pool_adapted_weights_and_keep_cost_variants_apart(tune):
    assert tune.group_of("dgcgnn+adapt5min") == tune.group_of("dgcgnn+adapt30steps") \
        == "dgcgnn+adapt"
    assert tune.group_of("lighterglue+i3") == "lighterglue+i3"
    assert all(rule == rule.at_least(FLOOR) for rule in tune.grid())
    assert VerifyConfig(enabled=False) not in tune.grid()


def test_the_margin_grows_until_leave_one_scene_out_is_clean(tune):
    """a: right 62, wrong 40 inliers; b: right 120, wrong 65. With 20 %: a alone gives 60 (50
    loosens to 40, which accepts a's wrong pose; 80 loses the right 62), which accepts b's 65:
    one false accept. With 35 %: no rule clean with it keeps a's 62 (60 loosens to 39), and
    none keeps b's 120 alone (100 loosens to 65), so each side gets the strictest rule, which
    refuses the other's wrong pose. Chosen on both with 35 %: the strictest again."""
    runs = [run("a", [pose("a1", True, 62), pose("a2", False, 40)]),
            run("b", [pose("b1", True, 120), pose("b2", False, 65)])]
    poses = tune.Poses.of(runs)
    assert tune.choose(poses, ["a"], 0.2).min_inliers == 60
    assert tune.leave_one_scene_out(poses, 0.2)[0] == {"a": 0, "b": 1}
    assert tune.choose(poses, ["a"], 0.35).min_inliers == max(tune.MIN_INLIERS)
    assert tune.leave_one_scene_out(poses, 0.35)[0] == {"a": 0, "b": 0}
    (choice,) = tune.tune(runs)
    assert choice.margin == 0.35 and choice.cv_false_accepts == 0
    assert choice.rule.min_inliers == max(tune.MIN_INLIERS)


def test_vectorised_acceptance_is_the_benchmarks(tune):
    """The grid's array form of a rule accepts exactly the poses benchmark_records.accepted
    does, threshold by threshold, at and around each boundary."""
    import itertools

    from dgcloc.benchmark_records import accepted

    queries = []
    for i, (inliers, rival, apart) in enumerate(itertools.product(
            (11, 12, 13, 49, 50, 51), (0, 5, 10, 20, 40), (0.0, 0.01, 0.03, None))):
        q = pose(f"q{i}", i % 2 == 0, inliers, rival)
        q.verification["solver_apart"] = apart  # None: the other solver found no pose
        queries.append(q)
    queries.append(QueryRecord("none", False, float("inf"), 180.0, None, 0, 0.1))
    poses = tune.Poses.of([run("a", queries)])
    rules = [VerifyConfig(enabled=False), FLOOR,
             *(FLOOR.at_least(VerifyConfig(min_inliers=n, min_coverage=c, max_rival_ratio=r,
                                           max_solver_apart=a))
               for n, c, r, a in itertools.product((12, 50), (0.0, 0.3, 0.31), (0.2, 0.4, 0.8),
                                                   (None, 0.01, 0.02)))]
    for rule in rules:
        assert list(poses.accepted(rule)) == [accepted(q, rule) for q in queries], rule
