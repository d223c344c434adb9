"""The one RGB-D pixel convention (dgcloc.datasets.rgbd): a depth pixel back-projected and
reprojected lands on itself, in the benchmark's depth map and in the training samples alike."""

import cv2
import numpy as np
import pytest

from dgcloc import features
from dgcloc.datasets import rgbd, sevenscenes
from dgcloc.geometry import Rigid3d
from dgcloc.io.features import read_features
from dgcloc.training import rgbd_samples

CALIB = rgbd.GOMATCH_7SCENES
NAMES = ("seq-01/frame-000000.color.png", "seq-02/frame-000000.color.png")


def depth_pixel(points_cam, calib=CALIB):
    """The depth pixel a camera-frame point projects into (truncated, keypoint convention)."""
    uv = rgbd.project(points_cam, calib.k_depth)
    return uv, uv.astype(np.int64)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A two-frame 7Scenes scene: blob texture (SIFT finds keypoints), a random depth map
    (every pixel its own depth, so a lookup one pixel off is caught), rigid poses."""
    root = tmp_path_factory.mktemp("7scenes")
    scene_dir = root / "stairs"
    rng = np.random.default_rng(0)
    for k, name in enumerate(NAMES):
        (scene_dir / name).parent.mkdir(parents=True)
        noise = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640, 3)).astype(np.float32), (0, 0), 3)
        image = cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        cv2.imwrite(str(scene_dir / name), image)
        stem = scene_dir / name.replace(".color.png", "")
        cv2.imwrite(f"{stem}.depth.png", rng.integers(800, 4000, (480, 640)).astype(np.uint16))
        world_from_cam = np.eye(4)
        world_from_cam[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.05 * k]))[0]
        world_from_cam[:3, 3] = [0.3 * k, -0.1, 1.0]
        np.savetxt(f"{stem}.pose.txt", world_from_cam)
    (scene_dir / "TestSplit.txt").write_text("sequence1\n")
    (scene_dir / "TrainSplit.txt").write_text("sequence2\n")
    feature_path = root / "features.h5"
    features.main(scene_dir, feature_path, list(NAMES), progress=False)
    return scene_dir, feature_path


def assert_lands_on_itself(points_world, keypoints, cam_from_world, camera, raw_depth):
    """Reprojection with the colour camera gives the keypoint back, and the point lies in the
    depth pixel whose reading made it, at exactly that depth."""
    points_cam = cam_from_world.transform(points_world)
    np.testing.assert_allclose(camera.project(points_cam), keypoints, atol=1e-9)
    col, row = depth_pixel(points_cam)[1].T
    np.testing.assert_allclose(points_cam[:, 2], raw_depth[row, col] / 1000.0, rtol=1e-12)


@pytest.mark.parametrize("offset", [0.25, 0.75])
def test_the_convention_on_hand_built_pixels(offset):
    # Colour keypoints that map to depth position (c + offset, r + offset): GoMatch's int()
    # reads pixel (c, r) for any offset in [0, 1) (nearest would read c + 1 at 0.75).
    cols, rows = np.meshgrid([3, 320, 500], [7, 240, 470])
    cells = np.c_[cols.ravel(), rows.ravel()]
    uvw = np.c_[cells + offset, np.ones(len(cells))] @ np.linalg.inv(CALIB.color_to_depth).T
    keypoints = uvw[:, :2] / uvw[:, 2:]
    depth = np.random.default_rng(1).integers(800, 4000, (480, 640)).astype(np.uint16)
    points = rgbd.backproject_keypoints(keypoints, depth, Rigid3d(), CALIB)
    assert points.keypoint_index.tolist() == list(range(9))
    uv, pixel = depth_pixel(points.xyz)
    np.testing.assert_allclose(uv, cells + offset, atol=1e-9)
    np.testing.assert_array_equal(pixel, cells)
    np.testing.assert_allclose(points.depth_m, depth[cells[:, 1], cells[:, 0]] / 1000.0)
    assert_lands_on_itself(points.xyz, keypoints, Rigid3d(), CALIB.color_camera(), depth)
    # The principal point (310, 234) of the keypoint convention is the optical axis, and it
    # is COLMAP's (310.5, 234.5).
    axis = rgbd.backproject_keypoints([[310.0, 234.0]], depth, Rigid3d(), CALIB).xyz
    np.testing.assert_allclose(axis[0, :2], 0, atol=1e-15)
    np.testing.assert_allclose(CALIB.color_camera().bearings(np.array([[310.0, 234.0]])), 0,
                               atol=1e-15)
    assert CALIB.color_camera().params[2:] == (310.5, 234.5)
    assert CALIB.depth_camera().params[2:] == (320.5, 240.5)


def test_depth_map_points_land_on_their_depth_pixel(scene):
    scene_dir, feature_path = scene
    inputs = sevenscenes.prepare_depth(scene_dir.parent, scene_dir.name)
    smap = inputs.build_map(feature_path)
    assert smap.image_names == [NAMES[1]] and smap.num_points > 100
    kp_idx, pt_idx = smap.observations(0)
    keypoints = read_features(feature_path, NAMES[1]).keypoints[kp_idx]
    raw = rgbd.read_depth(sevenscenes.frame_file(scene_dir, NAMES[1], "depth"), CALIB)
    assert_lands_on_itself(smap.xyz[pt_idx], keypoints, smap.cam_from_world(0),
                           smap.cameras[0], raw)


def test_training_samples_land_on_their_depth_pixel_and_match_the_map(scene):
    scene_dir, feature_path = scene
    frames = sevenscenes.scene_frames(scene_dir)
    source = rgbd_samples.RgbdSource(frames, pairs=[(1, 1)])
    sample = source.sample(0)
    raw = rgbd.read_depth(frames[1].depth_path, CALIB)
    # A self-pair: every db point is a GT match of the keypoint it was made from.
    assert sample.num_gt == sample.num_3d > 100
    i3, i2 = sample.gt_pairs.T
    assert_lands_on_itself(sample.xyz3d[i3], sample.keypoints2d[i2], sample.query_cam_from_world,
                           sample.query_camera, raw)
    np.testing.assert_allclose(sample.bearings3d[i3], sample.bearings2d[i2], atol=1e-6)
    # The same keypoints give the map's points bit for bit: one stack, not two.
    source._features[1] = read_features(feature_path, NAMES[1], with_descriptors=False)
    kp, xyz = source.back_project(1)
    smap = sevenscenes.prepare_depth(scene_dir.parent, scene_dir.name).build_map(feature_path)
    np.testing.assert_array_equal(kp, smap.observations(0)[0])
    np.testing.assert_array_equal(xyz, smap.xyz)
