"""The pose-guided second pass on a synthetic scene: it pulls a perturbed pose back onto the
map, and refuses a wrong one, whose pairs are no more than chance gives."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dgcloc import scene_map
from dgcloc.geometry import Camera, Rigid3d, rotation_angle_deg
from dgcloc.guided import GuidedConfig, guided_pass, match_near_projections, visible_points
from dgcloc.pnp import PnPConfig
from dgcloc.scene_map import SceneMap

CAMERA = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def scene(rng, n_points=600, n_clutter=400):
    """Points on a wall 4-8 m ahead; the query sees each (1 px noise) among clutter keypoints
    of random colours; one db image sees the first 500 points, another the rest."""
    pixels = rng.uniform([0, 0], [640, 480], (n_points, 2))
    depth = rng.uniform(4, 8, n_points)
    xyz = np.c_[CAMERA.bearings(pixels) * depth[:, None], depth]
    rgb = rng.integers(0, 256, (n_points, 3)).astype(np.uint8)
    keypoints = np.r_[pixels + rng.normal(0, 1.0, pixels.shape),
                      rng.uniform([0, 0], [640, 480], (n_clutter, 2))]
    colors = np.r_[np.clip(rgb + rng.normal(0, 8, rgb.shape), 0, 255),
                   rng.integers(0, 256, (n_clutter, 3))].astype(np.uint8)
    tracks = [[0] if i < 500 else [1] for i in range(n_points)]
    smap = SceneMap(
        point_ids=np.arange(n_points), xyz=xyz, rgb=rgb,
        track_offsets=scene_map._csr(np.ones(n_points, np.int64)),
        track_image=np.concatenate(tracks), image_names=["db0", "db1"], cameras=[CAMERA] * 2,
        cam_from_world_q=np.tile([1.0, 0, 0, 0], (2, 1)), cam_from_world_t=np.zeros((2, 3)),
        obs_offsets=np.zeros(3, np.int64), obs_keypoint=np.zeros(0, np.int64),
        obs_point=np.zeros(0, np.int64), obs_align_error=np.zeros(0, np.float32),
        n_model_observations=0)
    return smap, keypoints.astype(np.float32), colors


def perturbed(degrees, metres, rng):
    axis = rng.normal(size=3)
    rotation = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis))
    return Rigid3d(rotation.as_matrix(), rng.normal(size=3) * metres / np.sqrt(3))


def test_visible_points_are_those_of_the_retrieved_images():
    smap, _, _ = scene(np.random.default_rng(0))
    assert np.array_equal(visible_points(smap, np.array([1])), np.arange(500, 600))
    assert len(visible_points(smap, np.array([0, 1]))) == 600
    assert len(visible_points(smap, np.zeros(0, np.int64))) == 0


def test_pairs_are_one_to_one_and_respect_colour():
    rng = np.random.default_rng(1)
    smap, keypoints, colors = scene(rng)
    identity = Rigid3d(np.eye(3), np.zeros(3))
    found = match_near_projections(keypoints, colors, CAMERA, identity, smap.xyz, smap.rgb,
                                   4.0, 40.0)
    assert len(np.unique(found.point_index)) == len(found) == len(np.unique(found.keypoint_index))
    true = found.keypoint_index == found.point_index  # the first 600 keypoints are the points
    assert true.mean() > 0.95 and true.sum() > 550
    grey = match_near_projections(keypoints, np.full_like(colors, 255 - 128), CAMERA, identity,
                                  smap.xyz, np.zeros_like(smap.rgb), 4.0, 40.0)
    assert len(grey) == 0  # every colour 127 away: nothing pairs


def test_guided_pass_recovers_a_perturbed_pose():
    rng = np.random.default_rng(2)
    smap, keypoints, colors = scene(rng)
    truth = Rigid3d(np.eye(3), np.zeros(3))
    start = perturbed(1.5, 0.08, rng)
    assert rotation_angle_deg(start, truth) > 1.0
    out = guided_pass("q", keypoints, colors, CAMERA, smap, np.array([0, 1]), start,
                      PnPConfig(), GuidedConfig())
    assert out.pose.success, out.pose.failure
    assert rotation_angle_deg(out.pose.cam_from_world, truth) < 0.1
    assert np.linalg.norm(out.pose.cam_from_world.translation) < 0.01
    assert out.pose.num_inliers > 500 and out.lift > 5


def test_guided_pass_refuses_a_wrong_pose():
    """Sparse clutter: the wrong pose finds too few pairs. Dense grey points: it finds dozens,
    as many as the shifted control, so the lift over chance refuses it."""
    rng = np.random.default_rng(3)
    smap, keypoints, colors = scene(rng)
    out = guided_pass("q", keypoints, colors, CAMERA, smap, np.array([0, 1]),
                      perturbed(25.0, 2.0, rng), PnPConfig(), GuidedConfig())
    assert not out.pose.success and out.pose.rejected_pose is None  # not written as a guess
    smap, keypoints, colors = scene(np.random.default_rng(3), n_points=1200, n_clutter=300)
    colors[:], smap.rgb[:] = 128, 128
    out = guided_pass("q", keypoints, colors, CAMERA, smap, np.array([0, 1]),
                      perturbed(25.0, 2.0, rng), PnPConfig(), GuidedConfig())
    assert out.pose.num_inliers >= GuidedConfig().min_inliers and out.lift < 1.5
    assert not out.pose.success and "did not confirm" in out.pose.failure


def test_radii_must_shrink():
    with pytest.raises(ValueError, match="shrinking"):
        GuidedConfig(radii_px=(6.0, 12.0))
