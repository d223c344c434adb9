"""Hand-computed checks of both pose protocols, the AUC and the precision P."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest

from dgcloc.errors import DgclocError
from dgcloc.evaluation import (
    DEFAULT_THRESHOLDS,
    Evaluation,
    QueryError,
    RecallThreshold,
    check_estimate_names,
    check_gt_coverage,
    evaluate_poses,
    matching_precision,
    pose_error,
    quantile_linear,
    reprojection_auc,
)
from dgcloc.geometry import Rigid3d

INF = math.inf


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def assert_same_query(a: QueryError, b: QueryError) -> None:
    assert (a.name, a.localized) == (b.name, b.localized)
    for f in ("rotation_deg", "center_error", "translation_error"):
        assert same(getattr(a, f), getattr(b, f)), f


def test_pose_error_hand_computed():
    # GT: R = I, t = (1, 0, 0)  =>  C_gt = (-1, 0, 0).
    # Est: R = Rz(10°), t = (1, 0, 0.2).  t error = |(0, 0, 0.2)| = 0.2.
    # C_est = -Rz(10°)^T t = (-cos10, sin10, -0.2), so C_est - C_gt = (1 - cos10, sin10, -0.2)
    # and |.|^2 = 2 - 2 cos10 + 0.04 = (2 sin 5°)^2 + 0.2^2  => centre error ≈ 0.26530.
    gt = Rigid3d(np.eye(3), np.array([1.0, 0.0, 0.0]))
    est = Rigid3d(rot_z(10.0), np.array([1.0, 0.0, 0.2]))
    e = pose_error("q", est, gt)
    assert e.localized
    assert e.rotation_deg == pytest.approx(10.0, abs=1e-9)
    assert e.translation_error == pytest.approx(0.2, abs=1e-9)
    expected_center = math.hypot(2 * math.sin(math.radians(5.0)), 0.2)
    assert e.center_error == pytest.approx(expected_center, abs=1e-9)
    assert abs(e.center_error - e.translation_error) > 0.06


def test_world_change_keeps_center_and_rotation_but_not_translation():
    """Centre and rotation errors are frame-independent; the t-vector error is not."""
    gt = Rigid3d(rot_x(30.0), np.array([0.5, -1.0, 2.0]))
    est = Rigid3d(rot_x(30.0) @ rot_z(7.0), np.array([0.6, -1.1, 2.3]))
    world_from_new = Rigid3d(rot_z(40.0) @ rot_x(-20.0), np.array([3.0, 4.0, -5.0]))
    e0 = pose_error("q", est, gt)
    e1 = pose_error("q", est * world_from_new, gt * world_from_new)
    assert e1.rotation_deg == pytest.approx(e0.rotation_deg, abs=1e-9)
    assert e1.center_error == pytest.approx(e0.center_error, abs=1e-9)
    assert abs(e1.translation_error - e0.translation_error) > 1e-3


def test_failed_and_non_finite_estimates():
    gt = Rigid3d()
    for est in (None, Rigid3d(np.eye(3), np.array([np.nan, 0.0, 0.0]))):
        e = pose_error("q", est, gt)
        assert not e.localized
        assert e.center_error == INF and e.rotation_deg == 180.0
        assert math.isnan(e.translation_error)


def _queries() -> list[QueryError]:
    return [
        QueryError("a", True, 1.0, 0.1, 0.2),
        QueryError("b", True, 3.0, 0.3, 0.1),
        QueryError.failed("c"),
        QueryError.failed("d"),
    ]


def test_protocol_summaries_hand_computed():
    ev = Evaluation.from_queries(_queries(), DEFAULT_THRESHOLDS)
    h, g = ev.hloc, ev.gomatch
    assert (h.n_queries, h.n_localized, g.n_queries, g.n_localized) == (4, 2, 4, 2)
    # hloc: centre errors [0.1, 0.3, inf, inf]; linear quantile positions 0.75, 1.5, 2.25.
    assert h.median_translation == INF
    assert h.translation_quantiles == pytest.approx((0.25, INF, INF))
    # hloc rotations [1, 3, 180, 180].
    assert h.median_rotation_deg == pytest.approx(91.5)
    assert h.rotation_quantiles == pytest.approx((2.5, 91.5, 180.0))
    # gomatch: successful only, t errors [0.1, 0.2], rotations [1, 3].
    assert g.median_translation == pytest.approx(0.15)
    assert g.translation_quantiles == pytest.approx((0.125, 0.15, 0.175))
    assert g.rotation_quantiles == pytest.approx((1.5, 2.0, 2.5))
    assert g.translation_quantiles == pytest.approx(
        tuple(np.quantile([0.1, 0.2], [0.25, 0.5, 0.75]))
    )


def test_recall_is_strict_and_divided_by_all_queries():
    th = [RecallThreshold(0.25, 2.0), RecallThreshold(0.3, 5.0), RecallThreshold(0.5, 3.0)]
    ev = Evaluation.from_queries(_queries(), th)
    # (0.25, 2): only "a" in both protocols (b has R = 3).
    assert ev.hloc.recall[th[0]] == 0.25 and ev.gomatch.recall[th[0]] == 0.25
    # (0.3, 5): hloc centre 0.3 of "b" is not < 0.3; gomatch t 0.1 of "b" is.
    assert ev.hloc.recall[th[1]] == 0.25 and ev.gomatch.recall[th[1]] == 0.5
    # (0.5, 3): rotation 3 of "b" is not < 3.
    assert ev.hloc.recall[th[2]] == 0.25 and ev.gomatch.recall[th[2]] == 0.25


def test_evaluate_poses_failed_missing_and_extra():
    gt = {
        "a": Rigid3d(np.eye(3), np.zeros(3)),
        "b": Rigid3d(np.eye(3), np.array([0.0, 0.0, 1.0])),
        "c": Rigid3d(),
        "d": Rigid3d(),
    }
    est = {
        "a": Rigid3d(np.eye(3), np.array([0.01, 0.0, 0.0])),
        "b": Rigid3d(rot_z(1.0), np.array([0.0, 0.0, 1.0])),
        "c": None,
        "not_in_gt": Rigid3d(),
    }
    ev = evaluate_poses(est, gt)
    assert [q.name for q in ev.queries] == ["a", "b", "c", "d"]
    assert [q.localized for q in ev.queries] == [True, True, False, False]
    assert ev.hloc.median_translation == INF
    assert ev.hloc.median_rotation_deg == pytest.approx((1.0 + 180.0) / 2)
    assert ev.gomatch.median_translation == pytest.approx(0.005)
    assert ev.gomatch.median_rotation_deg == pytest.approx(0.5)
    assert ev.thresholds == DEFAULT_THRESHOLDS
    # (0.05, 5) holds for a and b: 2 of 4 queries in both protocols.
    assert ev.hloc.recall[DEFAULT_THRESHOLDS[0]] == 0.5
    assert ev.gomatch.recall[DEFAULT_THRESHOLDS[0]] == 0.5

    sub = evaluate_poses(est, gt, query_names=["d", "a"])
    assert [q.name for q in sub.queries] == ["d", "a"]
    with pytest.raises(DgclocError, match="ground-truth"):
        evaluate_poses(est, gt, query_names=["a", "zzz"])
    with pytest.raises(DgclocError, match="duplicate"):
        evaluate_poses(est, gt, query_names=["a", "a"])
    with pytest.raises(DgclocError):
        evaluate_poses(est, {})


def test_check_gt_coverage():
    gt = {f"q{i}.jpg": Rigid3d() for i in range(7)}
    check_gt_coverage([f"q{i}.jpg" for i in range(7)], gt, "gt.txt")
    check_gt_coverage({"q1.jpg": None}, gt)  # any iterable of names, e.g. a dict of cameras
    queries = [f"q{i}.jpg" for i in range(7)] + ["x.jpg", "y.jpg", "z.jpg"]
    with pytest.raises(DgclocError) as info:
        check_gt_coverage(queries, gt, "gt.txt")
    assert str(info.value).startswith(
        "gt.txt: 3 of 10 queries have no ground-truth pose, e.g. 'x.jpg'; check that"
    )
    assert info.value.path.name == "gt.txt"
    with pytest.raises(DgclocError, match="^1 of 8 queries has no ground-truth pose, e.g. 'x"):
        check_gt_coverage(queries[:8], gt)
    with pytest.raises(DgclocError, match="none of the 2 queries has a ground-truth pose"):
        check_gt_coverage(["x.jpg", "y.jpg"], gt)
    with pytest.raises(DgclocError, match="^query 'x.jpg' has no ground-truth pose"):
        check_gt_coverage(["x.jpg"], gt)


def test_evaluate_poses_names_not_in_gt(caplog):
    gt = {"a.jpg": Rigid3d(), "b.jpg": Rigid3d()}
    est = {"a.jpg": Rigid3d(), "c.jpg": Rigid3d()}
    with caplog.at_level(logging.WARNING, logger="dgcloc"):
        ev = evaluate_poses(est, gt, gt_path="gt.txt")
    assert [q.localized for q in ev.queries] == [True, False]
    [record] = [r for r in caplog.records if r.name == "dgcloc"]
    assert record.levelno == logging.WARNING
    assert record.getMessage() == (
        "1 of 2 estimated poses has no ground-truth pose in gt.txt and is not evaluated, "
        "e.g. 'c.jpg'; check that the poses and the ground truth use the same image names"
    )
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dgcloc"):
        check_estimate_names(["a.jpg", "x", "y"], gt)
        evaluate_poses({"a.jpg": None}, gt)  # a failed estimate is still a known name
    [record] = caplog.records
    assert record.getMessage().startswith("2 of 3 estimated poses have no ground-truth pose and")

    # None of the names match: the wrong pair of files, not a run that failed everywhere.
    wrong = {"seq1/frame-000000.png": Rigid3d(), "seq1/frame-000001.png": None}
    with pytest.raises(DgclocError) as info:
        evaluate_poses(wrong, gt, gt_path="gt.txt")
    assert str(info.value).startswith(
        "gt.txt: none of the 2 estimated poses is in the ground truth, "
        "e.g. 'seq1/frame-000000.png'; check that"
    )
    with pytest.raises(DgclocError, match="only estimated pose, 'x', is not in the ground"):
        evaluate_poses({"x": Rigid3d()}, gt, query_names=["a.jpg"])
    assert len(evaluate_poses({}, gt).queries) == 2  # no estimates: all failed, no error


def test_evaluate_poses_messages_are_plain():
    gt = {"a": Rigid3d(), "b": Rigid3d()}
    with pytest.raises(DgclocError) as info:
        evaluate_poses({}, gt, query_names=["a", "b", "b", "a"])
    assert str(info.value) == "duplicate query names: 'a', 'b'"
    with pytest.raises(DgclocError) as info:
        evaluate_poses({}, gt, query_names=["zzz"], gt_path="gt.txt")
    assert str(info.value).startswith("gt.txt: query 'zzz' has no ground-truth pose;")


def test_no_successful_query():
    ev = Evaluation.from_queries([QueryError.failed("x"), QueryError.failed("y")])
    assert math.isnan(ev.gomatch.median_translation)
    assert math.isnan(ev.gomatch.median_rotation_deg)
    assert ev.hloc.median_translation == INF and ev.hloc.median_rotation_deg == 180.0
    assert all(r == 0.0 for r in ev.hloc.recall.values())
    assert all(r == 0.0 for r in ev.gomatch.recall.values())


def test_dict_round_trip_with_inf_and_nan():
    ev = Evaluation.from_queries(_queries(), [(0.25, 2.0), (5.0, 10.0)])
    text = json.dumps(ev.to_dict(), allow_nan=False)
    d = json.loads(text)
    assert d["hloc"]["median_translation"] is None
    assert d["queries"][2]["center_error"] is None
    assert d["queries"][2]["translation_error"] is None
    back = Evaluation.from_dict(d)
    assert back.thresholds == ev.thresholds
    for a, b in zip(back.queries, ev.queries, strict=True):
        assert_same_query(a, b)
    for p in ("hloc", "gomatch"):
        sa, sb = back.summary(p), ev.summary(p)
        assert same(sa.median_translation, sb.median_translation)
        assert all(map(same, sa.translation_quantiles, sb.translation_quantiles))
        assert sa.recall == sb.recall
    with pytest.raises(DgclocError):
        Evaluation.from_dict({"format": "other"})
    with pytest.raises(DgclocError, match=r"^not a dgcloc.evaluation/1 record \(no format\)$"):
        Evaluation.from_dict({})
    with pytest.raises(DgclocError, match="no 'queries' entry"):
        Evaluation.from_dict({k: v for k, v in d.items() if k != "queries"})
    with pytest.raises(DgclocError, match="wrong value"):
        Evaluation.from_dict({**d, "queries": [{**d["queries"][0], "rotation_deg": "x"}]})


def test_quantile_linear_matches_numpy_on_finite():
    rng = np.random.default_rng(0)
    x = rng.random(17)
    for q in (0.0, 0.25, 0.5, 0.75, 1.0):
        assert quantile_linear(x, q) == pytest.approx(float(np.quantile(x, q)), abs=1e-12)
    assert quantile_linear([INF, INF], 0.5) == INF
    assert math.isnan(quantile_linear([], 0.5))


def test_reprojection_auc_hand_computed():
    # Sorted [0.5, 2, 20, inf], recall 1/4..4/4, curve starts at (0, 0).
    # τ=1:  points (0,0) (0.5,.25) (1,.25): 0.5*.125 + 0.5*.25 = 0.1875          -> 18.75
    # τ=5:  (0,0) (0.5,.25) (2,.5) (5,.5): .0625 + 1.5*.375 + 3*.5 = 2.125; /5   -> 42.5
    # τ=10: same to 2, then (10,.5): .0625 + .5625 + 8*.5 = 4.625; /10           -> 46.25
    auc = reprojection_auc([0.5, 2, INF, 20], (1, 5, 10))
    assert auc == pytest.approx({1.0: 18.75, 5.0: 42.5, 10.0: 46.25}, abs=1e-12)
    # An error exactly at τ is cut off (searchsorted left): area 0.
    assert reprojection_auc([1.0], (1,))[1.0] == 0.0
    assert reprojection_auc([np.nan, 0.0], (1,))[1.0] == pytest.approx(50.0)
    assert reprojection_auc([], (1, 5)) == {1.0: 0.0, 5.0: 0.0}


def test_matching_precision():
    # (5/10 + 0 (failed, no matches) + 3/12) / 3 = 0.25 -> 25 %.
    assert matching_precision([5, 0, 3], [10, 0, 12]) == pytest.approx(25.0)
    assert math.isnan(matching_precision([], []))
    with pytest.raises(ValueError):
        matching_precision([11], [10])
    with pytest.raises(ValueError):
        matching_precision([1, 2], [3])


def test_threshold_label_and_duplicates():
    assert RecallThreshold(0.25, 2).label("m") == "(0.25 m, 2°)"
    with pytest.raises(ValueError):
        Evaluation.from_queries(_queries(), [(0.25, 2), (0.25, 2)])
