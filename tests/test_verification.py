"""Pose verification and the LO refinement of the OpenCV solver, on constructed cases."""

import numpy as np
import pytest
from builders import toy_map

from dgcloc.geometry import Camera, Rigid3d, rotation_angle_deg
from dgcloc.pnp import PnPConfig, confs, estimate_pose
from dgcloc.verification import (
    DEFAULTS,
    Verification,
    VerifyConfig,
    coverage,
    default_for,
    support_images,
    verify,
)

CAMERA = Camera("SIMPLE_PINHOLE", 1000, 800, (800.0, 500.0, 400.0))


def scene(rng, n, cam_from_world, region=((0, 0), (1000, 800)), depth=(2.0, 10.0)):
    """``n`` keypoints in ``region`` of the image and the world points they see."""
    pixels = rng.uniform(region[0], region[1], (n, 2))
    z = rng.uniform(*depth, n)
    cam = np.c_[(pixels + 0.5 - [500, 400]) / 800, np.ones(n)] * z[:, None]
    world = (cam - cam_from_world.translation) @ cam_from_world.rotation
    return pixels, world


DEFAULT = VerifyConfig()


def verified(result, keypoints, support=3, conf=DEFAULT):
    result.verification = verify(keypoints, result.inlier_mask, (1000, 800), support)
    return result.verified(conf)


def test_correct_pose_with_spread_inliers_is_accepted(rng):
    truth = Rigid3d.from_quat_wxyz(np.array([1.0, 0.05, -0.02, 0.01]), np.array([0.3, 0, 1]))
    pixels, world = scene(rng, 300, truth)
    pixels[:100] = rng.uniform(0, [1000, 800], (100, 2))  # a third are outliers
    result = verified(estimate_pose("q", pixels, world, CAMERA), pixels)
    assert result.success and result.failure is None
    assert result.verification.num_inliers >= 180 and result.verification.coverage > 0.5
    assert np.linalg.norm(result.cam_from_world.translation - truth.translation) < 0.02


def test_wrong_pose_from_a_few_clustered_matches_is_rejected(rng):
    """Twelve matches in one corner agree on a wrong pose; the rest are outliers. RANSAC
    reports it with 12 inliers; verification refuses it and keeps it as the rejected pose."""
    wrong = Rigid3d.from_quat_wxyz(np.array([0.9, 0.3, 0.2, 0.1]), np.array([3.0, -2, 5]))
    pixels, world = scene(rng, 12, wrong, region=((20, 20), (140, 120)))
    noise_px = rng.uniform(0, [1000, 800], (80, 2))
    noise_xyz = rng.uniform(-10, 10, (80, 3))
    keypoints, points = np.r_[pixels, noise_px], np.r_[world, noise_xyz]
    raw = estimate_pose("q", keypoints, points, CAMERA)
    assert raw.success and raw.num_inliers >= 12  # a confident pose without verification
    result = verified(raw, keypoints, support=1)
    assert not result.success and result.rejected_pose is raw.cam_from_world
    assert result.failure.startswith("rejected by verification")
    assert "inliers" in result.failure and "coverage" in result.failure
    record = result.log_record()
    assert record["cam_from_world"] is None and record["rejected_cam_from_world"] is not None
    assert record["verification"]["num_inliers"] == raw.num_inliers
    # --no-verify: every estimated pose is written, hloc-style.
    assert verified(raw, keypoints, conf=VerifyConfig(enabled=False)).success


def test_coverage_and_support_images():
    grid = np.array([[10, 10], [990, 790], [500, 400], [505, 405]])
    assert coverage(grid, (1000, 800), grid=8) == 3 / 64
    assert coverage(np.zeros((0, 2)), (1000, 800)) == 0.0
    m = toy_map()  # tracks: p0 {0,1,2}, p1 {0,1}, p2 {1,2}, p3 {0,2}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("dgcloc.verification.SUPPORT_MIN_POINTS", 2)
        assert support_images(np.array([0, 1, 2]), m.track_offsets, m.track_image,
                              np.array([0, 1, 2])) == 3  # 0: p0 p1; 1: p0 p1 p2; 2: p0 p2
        assert support_images(np.array([0, 1]), m.track_offsets, m.track_image,
                              np.array([0, 2])) == 1  # only image 0 sees two of them
    assert support_images(np.array([], np.int64), m.track_offsets, m.track_image,
                          np.array([0])) == 0


def test_verify_config_ranges():
    from dgcloc.errors import DgclocError

    with pytest.raises(DgclocError, match="--min-coverage must be in"):
        VerifyConfig(min_coverage=1.5)
    with pytest.raises(DgclocError, match="--min-inliers must be an integer"):
        VerifyConfig(min_inliers=0)


def test_local_optimization_reduces_the_error_of_outliers_near_the_threshold(rng):
    """Matches displaced by 5-11 px (inside the 12 px RANSAC threshold) pull one LM on all
    RANSAC inliers; LO re-selects and fits robustly, as pycolmap's LO-RANSAC does."""
    errors = {"lo": [], "one_lm": [], "pycolmap": []}
    for _ in range(8):
        truth = Rigid3d.from_quat_wxyz(np.r_[1, rng.normal(0, 0.1, 3)], rng.normal(0, 0.5, 3))
        pixels, world = scene(rng, 300, truth)
        noisy = pixels + rng.normal(0, 1.0, pixels.shape)
        direction = rng.normal(size=(60, 2))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        noisy[:60] = pixels[:60] + direction * rng.uniform(5, 11, (60, 1))
        noisy[60:120] = rng.uniform(0, [1000, 800], (60, 2))
        for key, conf in (("lo", PnPConfig()), ("one_lm", PnPConfig(local_optimization=False)),
                          ("pycolmap", PnPConfig(solver="pycolmap"))):
            pose = estimate_pose("q", noisy, world, CAMERA, conf).cam_from_world
            errors[key].append(np.linalg.norm(pose.translation - truth.translation))
            assert rotation_angle_deg(pose, truth) < 1.0
    lo, one_lm, colmap = (np.median(errors[k]) for k in ("lo", "one_lm", "pycolmap"))
    assert lo < 0.7 * one_lm
    assert lo < 1.5 * colmap


def test_the_papers_protocol_runs_one_lm():
    conf = confs["dgcgnn"]
    assert not conf.local_optimization
    assert (conf.method, conf.max_error_normalized, conf.iterations, conf.confidence) == (
        "ap3p", 0.001, 1000, 0.99)


def test_adapted_weights_have_their_own_rule():
    """Weights adapted to the map (a benchmark label, or the flag from the weights file) verify
    with the adapted rule; a matcher without a tuned rule gets the strict class default."""
    adapted = DEFAULTS["dgcgnn+adapt"]
    assert default_for("dgcgnn+adapt5min") == default_for("dgcgnn", adapted=True) == adapted
    assert default_for("dgcgnn+adapt30steps") == adapted
    assert default_for("dgcgnn") == DEFAULTS["dgcgnn"]
    assert default_for("sift-nn", adapted=True) == VerifyConfig()
    assert default_for("unknown") == VerifyConfig()


def test_the_rule_follows_the_keypoints_a_descriptor_free_matcher_ran_on():
    """DGC-GNN on XFeat keypoints verifies with its own rule, named by the benchmark label or
    by the features' detector; matchers on their own keypoints keep theirs."""
    on_xfeat = DEFAULTS["dgcgnn@xfeat"]
    assert default_for("dgcgnn@xfeat") == default_for("dgcgnn", detector="xfeat") == on_xfeat
    assert default_for("dgcgnn", detector="sift") == DEFAULTS["dgcgnn"]
    assert default_for("xfeat-nn", detector="xfeat") == DEFAULTS["xfeat-nn"]
    assert default_for("lighterglue", detector="xfeat") == DEFAULTS["lighterglue"]
    assert default_for("lighterglue+dc95") == default_for("lighterglue")
    assert default_for("dgcgnn@xfeat+adapt5min") == DEFAULTS["dgcgnn+adapt"]
    assert default_for("dgcgnn", detector="disk") == VerifyConfig()  # never tuned


def test_the_floor_refuses_a_handful_of_inliers_with_an_equal_rival_for_every_matcher():
    """The stairs case: 5 inliers of 25 matches, a rival pose of 5 (ratio 1.0). No matcher's
    default accepts it, on any keypoints, adapted or not; every default stands on the floor."""
    from dgcloc import matchers
    from dgcloc.verification import FLOOR

    weak = Verification(num_inliers=5, inlier_ratio=0.2, coverage=0.3, support_images=3,
                        rival_inliers=5)
    strong_rival = Verification(num_inliers=40, inlier_ratio=0.5, coverage=0.5,
                                support_images=5, rival_inliers=38)
    names = [*matchers.available(), *DEFAULTS, "unknown"]
    for name in names:
        for detector in (None, "sift", "xfeat"):
            for adapted in (False, True):
                rule = default_for(name, adapted, detector)
                assert rule == rule.at_least(FLOOR), (name, detector, adapted)
                assert weak.failures(rule), (name, detector, adapted)
                assert strong_rival.failures(rule), (name, detector, adapted)


def test_rules_combine_and_loosen_threshold_by_threshold():
    strict = VerifyConfig(min_inliers=40, min_coverage=0.1, max_rival_ratio=0.5)
    loose = VerifyConfig(min_inliers=12, min_coverage=0.2, max_rival_ratio=0.8)
    both = strict.at_least(loose)
    assert (both.min_inliers, both.min_coverage, both.max_rival_ratio) == (40, 0.2, 0.5)
    looser = strict.loosened(0.2)
    assert (looser.min_inliers, looser.max_rival_ratio) == (32, 0.6)
    assert looser.min_coverage == pytest.approx(0.08)
    assert VerifyConfig(max_rival_ratio=0.9).loosened(0.2).max_rival_ratio == 1.0
    agree = VerifyConfig(max_solver_apart=0.01)
    assert strict.at_least(agree).max_solver_apart == 0.01
    assert strict.at_least(loose).max_solver_apart is None  # not tested unless a rule asks
    assert agree.loosened(0.2).max_solver_apart == pytest.approx(0.012)


def test_the_two_solvers_agreement_is_measured_and_tested():
    """The other PnP solver's camera, as a fraction of the inlier depth: a pose it contradicts
    fails a rule that tests agreement, and one it cannot estimate counts as ∞ (None in JSON)."""
    from dgcloc.verification import solver_apart

    pose = Rigid3d(np.eye(3), np.zeros(3))
    points = np.array([[0, 0, 10.0], [1, 0, 10.0], [0, 1, 10.0]])
    moved = Rigid3d(np.eye(3), np.array([0.0, 0.0, -0.3]))  # its centre 0.3 further back
    apart = solver_apart(pose, moved, points)
    assert apart == pytest.approx(0.3 / np.median(np.linalg.norm(points, axis=1)))
    assert solver_apart(pose, None, points) == np.inf
    near = Verification(100, 0.5, 0.4, 3, 5, solver_apart=0.004)
    far = Verification(100, 0.5, 0.4, 3, 5, solver_apart=0.03)
    rule = VerifyConfig(min_inliers=12, min_coverage=0.0, max_solver_apart=0.01)
    assert near.failures(rule) == [] and near.failures(VerifyConfig(min_inliers=12)) == []
    assert far.failures(rule) == ["the other PnP solver puts the camera 3.0% of the inlier "
                                  "depth away (> 1.0%)"]
    lost = Verification(100, 0.5, 0.4, 3, 5, solver_apart=np.inf)
    assert lost.to_dict()["solver_apart"] is None
    assert Verification(**lost.to_dict()).solver_apart == np.inf
    assert Verification(100, 0.5, 0.4, 3, 5).failures(rule) == []  # records before the test
