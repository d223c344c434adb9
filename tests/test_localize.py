import numpy as np
import pytest

from dgcloc.geometry import Camera, Rigid3d, quat_wxyz_to_rotmat
from dgcloc.pnp import PnPConfig, confs, estimate_pose, refine_cauchy

CAMERA = Camera("SIMPLE_RADIAL", 1024, 768, (800.0, 512.0, 384.0, -0.03))


def synthetic_scene(rng, n=300, outlier_ratio=0.0, noise_px=0.0):
    """World points seen by a known camera; a fraction of the 2D points replaced by junk."""
    cam_from_world = Rigid3d(quat_wxyz_to_rotmat([0.9, 0.2, -0.3, 0.1]), [0.5, -0.3, 2.0])
    points_cam = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(4, 12, n)]
    keep = np.abs(points_cam[:, :2] / points_cam[:, 2:]).max(1) < 0.55
    points_cam = points_cam[keep]
    points_world = cam_from_world.inverse().transform(points_cam)
    keypoints = CAMERA.project(points_cam) + rng.normal(0, noise_px, (len(points_cam), 2))
    n_out = int(round(outlier_ratio * len(keypoints)))
    outliers = rng.choice(len(keypoints), n_out, replace=False)
    keypoints[outliers] = rng.uniform([0, 0], [1024, 768], (n_out, 2))
    return cam_from_world, keypoints, points_world, outliers


@pytest.mark.parametrize("conf_name", ["default", "dgcgnn", "hloc"])
def test_exact_pose_without_noise(rng, conf_name):
    gt, kp, xyz, _ = synthetic_scene(rng)
    res = estimate_pose("q", kp, xyz, CAMERA, confs[conf_name])
    assert res.success and res.num_inliers == len(kp)
    np.testing.assert_allclose(res.cam_from_world.rotation, gt.rotation, atol=1e-6)
    np.testing.assert_allclose(res.cam_from_world.translation, gt.translation, atol=1e-6)


@pytest.mark.parametrize("solver", ["opencv", "pycolmap"])
@pytest.mark.parametrize("outlier_ratio", [0.3, 0.6, 0.8])
def test_known_outlier_ratios(rng, solver, outlier_ratio):
    gt, kp, xyz, outliers = synthetic_scene(rng, n=400, outlier_ratio=outlier_ratio, noise_px=0.5)
    conf = PnPConfig(solver=solver, max_error_px=4.0)
    res = estimate_pose("q", kp, xyz, CAMERA, conf)
    assert res.success
    is_outlier = np.zeros(len(kp), bool)
    is_outlier[outliers] = True
    # Almost every true inlier is found and (nearly) no outlier accepted.
    assert res.inlier_mask[~is_outlier].mean() > 0.95
    assert res.inlier_mask[is_outlier].sum() <= 0.02 * len(kp)
    assert np.linalg.norm(res.cam_from_world.translation - gt.translation) < 0.05
    cos = (np.trace(res.cam_from_world.rotation.T @ gt.rotation) - 1) / 2
    assert np.degrees(np.arccos(min(cos, 1.0))) < 0.5


def test_seeded_ransac_is_reproducible(rng):
    _, kp, xyz, _ = synthetic_scene(rng, outlier_ratio=0.5, noise_px=1.0)
    a = estimate_pose("q", kp, xyz, CAMERA)
    b = estimate_pose("q", kp, xyz, CAMERA)
    np.testing.assert_array_equal(a.cam_from_world.rotation, b.cam_from_world.rotation)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


def test_too_few_matches_fails_without_a_pose(rng):
    _, kp, xyz, _ = synthetic_scene(rng)
    res = estimate_pose("q", kp[:3], xyz[:3], CAMERA)
    assert not res.success and res.cam_from_world is None
    assert "only 3 matches" in res.failure
    assert res.log_record()["success"] is False


def test_pure_outliers_fail(rng):
    _, kp, xyz, _ = synthetic_scene(rng, outlier_ratio=1.0)
    res = estimate_pose("q", kp[:12], xyz[:12], CAMERA, PnPConfig(max_error_px=0.5,
                                                                    min_inliers=10))
    assert not res.success


def test_cauchy_refinement_minimises_the_per_match_loss(rng):
    """refine_cauchy reaches at least the minimum that scipy's generic solver finds for the
    same per-match Cauchy cost (loss on the whole 2D error), from a perturbed start."""
    import cv2
    from scipy.optimize import least_squares

    world = rng.uniform(-1, 1, (300, 3)) + [0, 0, 5]
    truth = np.r_[0.1, -0.2, 0.05, 0.1, 0.2, 0.3]
    projected = cv2.projectPoints(world, truth[:3], truth[3:], np.eye(3), None)[0].reshape(-1, 2)
    bearings = projected + rng.normal(0, 1 / 700, projected.shape)
    bearings[:100] += rng.uniform(-0.02, 0.02, (100, 2))  # outliers up to 14 px
    scale = 1 / 700

    def norms(p):
        proj = cv2.projectPoints(world, p[:3], p[3:], np.eye(3), None)[0].reshape(-1, 2)
        return np.linalg.norm(proj - bearings, axis=1)

    def cost(p):
        return np.log1p((norms(p) / scale) ** 2).sum()

    start = truth + np.r_[0.01, 0.01, -0.01, 0.02, -0.02, 0.05]
    refined = refine_cauchy(world, bearings, start, scale)
    generic = least_squares(norms, start, loss="cauchy", f_scale=scale, max_nfev=5000).x
    assert cost(refined) <= cost(generic) + 1e-6
    assert cost(refined) < 0.5 * cost(start)
    assert np.linalg.norm(refined[3:] - truth[3:]) < 0.01


def test_cauchy_refinement_is_exact_without_noise(rng):
    import cv2

    world = rng.uniform(-1, 1, (50, 3)) + [0, 0, 4]
    truth = np.r_[-0.05, 0.1, 0.2, -0.3, 0.1, 0.5]
    bearings = cv2.projectPoints(world, truth[:3], truth[3:], np.eye(3), None)[0].reshape(-1, 2)
    refined = refine_cauchy(world, bearings, truth + 0.01, 1 / 500)
    np.testing.assert_allclose(refined, truth, atol=1e-9)
