"""Synthetic renders: ray casting with occlusion, texture lookup, seeded samples."""

from pathlib import Path

import cv2
import numpy as np
import pytest

import dgcloc
from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera, Rigid3d
from dgcloc.training import render, synthetic
from dgcloc.training.samples import item_rng

# The bundled demo photos: textures without the shared datasets.
TEXTURES = Path(dgcloc.__file__).parent / "data" / "sacre_coeur"


@pytest.fixture(scope="module")
def bank():
    return render.TextureBank.from_folders(TEXTURES, max_side=320)


def two_planes() -> render.PlanarScene:
    """A 1×1 m square at z = 2 in front of a 20×20 m wall at z = 5 (camera at the origin)."""
    origin = np.array([[-0.5, -0.5, 2.0], [-10.0, -10.0, 5.0]])
    u = np.array([[1.0, 0, 0], [20.0, 0, 0]])
    v = np.array([[0, 1.0, 0], [0, 20.0, 0]])
    return render.PlanarScene(
        kind="test", origin=origin, u=u, v=v, texture=np.zeros(2, int),
        texels_per_m=np.full(2, 100.0), tex_offset=np.zeros((2, 2)), shade=np.ones((2, 3)),
        camera_lo=np.full(3, -1.0), camera_hi=np.full(3, 1.0), solids=[],
        targets=np.arange(2), sky=np.zeros((2, 3)))


def test_pixel_grid_is_the_camera_convention():
    cam = Camera("PINHOLE", 64, 48, (50.0, 55.0, 31.0, 25.0))
    xs, ys = render._grid(cam)
    pix = np.array([[0, 0], [63, 47], [10, 20]], float)
    np.testing.assert_allclose(np.c_[xs[[0, 63, 10]], ys[[0, 47, 20]]], cam.bearings(pix),
                               atol=1e-6)


def test_nearest_hit_gives_occlusion():
    scene = two_planes()
    cam = Camera("PINHOLE", 100, 100, (100.0, 100.0, 50.0, 50.0))
    t, plane, a, b = render.cast_pixels(scene, cam, Rigid3d())
    assert plane[50, 50] == 0 and t[50, 50] == pytest.approx(2.0)
    assert plane[0, 0] == 1 and t[0, 0] == pytest.approx(5.0)
    assert a[50, 50] == pytest.approx(0.5 + 0.5 / 100 / 0.5 * 1.0, abs=0.01)
    # The front square covers |x/z| ≤ 0.25: pixels 25 … 74.
    assert (plane[50, 25:75] == 0).all() and plane[50, 24] == plane[50, 75] == 1
    # Visibility from the camera: a wall point behind the square is hidden.
    src = synthetic.SyntheticSource.__new__(synthetic.SyntheticSource)
    pts = np.array([[0.0, 0.0, 5.0], [3.0, 0.0, 5.0], [0.0, 0.0, 2.0]])
    np.testing.assert_array_equal(src._visible(scene, Rigid3d(), pts), [False, True, True])


def test_cast_pixels_equals_cast_rays_on_random_scenes(bank):
    rng = item_rng(0, 1)
    src = synthetic.SyntheticSource(bank)
    cam = Camera("PINHOLE", 160, 120, (120.0, 120.0, 80.0, 60.0))
    for kind in synthetic.KINDS:
        scene = synthetic.build_scene(kind, rng, bank)
        pose = src._db_pose(scene, rng)
        t, plane, _, _ = render.cast_pixels(scene, cam, pose)
        xs, ys = render._grid(cam)
        rays = np.stack(np.broadcast_arrays(xs[None], ys[:, None], np.float32(1)), -1)
        dirs = rays.reshape(-1, 3) @ pose.rotation.astype(np.float32)
        t_ref, plane_ref, _, _ = render.cast_rays(scene, pose.origin_of_source, dirs)
        assert (plane.ravel() == plane_ref).mean() > 0.999, kind
        hit = np.isfinite(t_ref)
        np.testing.assert_allclose(t.ravel()[hit], t_ref[hit], rtol=1e-3)


def test_bilinear_lookup_mirrors():
    tex = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3) * 3
    x = np.array([0.0, 3.0, -1.0, 4.0, 5.0, 1.5])
    y = np.zeros(6)
    got = render._bilinear(tex, x, y)
    # Mirrored repeat: texel -1 → 0, 4 → 3, 5 → 2; 1.5 is the mean of texels 1 and 2.
    expected = tex[0, [0, 3, 0, 3, 2, 1]].astype(np.float32)
    expected[5] = (tex[0, 1].astype(np.float32) + tex[0, 2]) / 2
    np.testing.assert_allclose(got, expected, atol=1.0)


def test_look_at_centres_the_target():
    center, target = np.array([1.0, 1.5, -2.0]), np.array([3.0, 1.0, 4.0])
    pose = synthetic.look_at(center, target)
    p = pose.transform(target)
    assert p[2] > 0 and np.allclose(p[:2], 0, atol=1e-9)
    above = pose.transform(target + render.UP)
    assert above[1] < 0  # image y points down
    assert synthetic.look_at(center, center + render.UP) is None


def test_samples_are_seeded_and_geometrically_exact(bank):
    config = synthetic.SyntheticConfig(kinds=("facades", "room"))
    a = synthetic.SyntheticSource(bank, config).sample(0, seed=7)
    b = synthetic.SyntheticSource(render.TextureBank.from_folders(TEXTURES, max_side=320),
                                  config).sample(0, seed=7)
    assert a.equals(b)
    assert a.name.startswith("synthetic:7:0:")
    c = synthetic.SyntheticSource(bank, config).sample(1, seed=7)
    assert not a.equals(c)
    for s in (a, c):
        assert s.num_gt >= 30 and s.num_2d <= 1024 and s.num_3d <= 1024
        i3, i2 = s.gt_pairs.T
        q = s.query_cam_from_world.transform(s.xyz3d[i3])
        assert np.linalg.norm(q[:, :2] / q[:, 2:] - s.bearings2d[i2], axis=1).max() < 0.001
        # The query is the db view rotated by 5–30° and moved.
        center = s.db_cam_from_world.origin_of_source
        angle = np.degrees(np.arccos(np.clip(
            (np.trace(s.query_cam_from_world.rotation @ s.db_cam_from_world.rotation.T) - 1) / 2,
            -1, 1)))
        assert 5 - 1e-6 <= angle <= 30 + 1e-6
        assert np.linalg.norm(s.query_cam_from_world.origin_of_source - center) > 0


def test_back_projection_lands_on_the_first_hit(bank):
    rng = item_rng(3, 0)
    src = synthetic.SyntheticSource(bank)
    scene = synthetic.build_scene("boxes", rng, bank)
    pose = src._db_pose(scene, rng)
    cam = Camera("PINHOLE", 200, 150, (150.0, 150.0, 100.0, 75.0))
    keypoints = rng.uniform([0, 0], [199, 149], (300, 2))
    xyz, keep = src._back_project(scene, cam, pose, keypoints)
    assert len(keep) > 100
    proj = cam.project(pose.transform(xyz))
    np.testing.assert_allclose(proj, keypoints[keep], atol=1e-6)
    assert src._visible(scene, pose, xyz).all()


def test_bad_texture_input(tmp_path):
    with pytest.raises(DgclocError, match="texture folder not found"):
        render.TextureBank.from_folders(tmp_path / "none")
    with pytest.raises(DgclocError, match="no images found"):
        render.TextureBank.from_folders(tmp_path)
    with pytest.raises(DgclocError, match="unknown scene kinds"):
        synthetic.SyntheticConfig(kinds=("cave",))


def test_featureless_textures_fail_with_a_clear_error(tmp_path):
    cv2.imwrite(str(tmp_path / "grey.png"), np.full((64, 64, 3), 128, np.uint8))
    src = synthetic.SyntheticSource(render.TextureBank.from_folders(tmp_path),
                                    synthetic.SyntheticConfig(max_attempts=2))
    with pytest.raises(DgclocError, match="textures have structure"):
        src.sample(0)
