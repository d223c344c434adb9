import numpy as np
import pycolmap
import pytest

from dgcloc.geometry import (
    Camera,
    Rigid3d,
    camera_center,
    quat_wxyz_to_rotmat,
    rotation_angle_deg,
    rotmat_to_quat_wxyz,
)


def random_rotation(rng):
    q = rng.normal(size=4)
    return quat_wxyz_to_rotmat(q / np.linalg.norm(q))


def test_quaternion_round_trip(rng):
    for _ in range(50):
        R = random_rotation(rng)
        q = rotmat_to_quat_wxyz(R)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
        np.testing.assert_allclose(quat_wxyz_to_rotmat(q), R, atol=1e-12)


def test_quaternion_order_is_wxyz_and_matches_pycolmap():
    # 90° about z: w = cos45°, z = sin45°.
    q_wxyz = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    R = quat_wxyz_to_rotmat(q_wxyz)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    pose = Rigid3d.from_quat_wxyz(q_wxyz, [1, 2, 3])
    pc = pose.to_pycolmap()
    np.testing.assert_allclose(pc.rotation.quat, [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(pc.rotation.matrix(), R, atol=1e-12)
    back = Rigid3d.from_pycolmap(pc)
    np.testing.assert_allclose(back.rotation, R, atol=1e-12)


def test_cam_from_world_direction_and_centre(rng):
    cam_from_world = Rigid3d(random_rotation(rng), rng.normal(size=3))
    centre = camera_center(cam_from_world)
    # The camera centre maps to the camera origin.
    np.testing.assert_allclose(cam_from_world.transform(centre), 0, atol=1e-12)
    world_from_cam = cam_from_world.inverse()
    np.testing.assert_allclose(world_from_cam.translation, centre, atol=1e-12)
    ident = cam_from_world * world_from_cam
    np.testing.assert_allclose(ident.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.translation, 0, atol=1e-12)
    # Same convention as pycolmap's Rigid3d.
    x = rng.normal(size=3)
    np.testing.assert_allclose(
        cam_from_world.to_pycolmap() * x, cam_from_world.transform(x), atol=1e-12
    )


def test_from_matrix_snaps_onto_so3(rng):
    rotation, t = random_rotation(rng), rng.normal(size=3)
    noisy = rotation + 1e-4 * rng.normal(size=(3, 3))  # a text pose.txt's precision
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = noisy, t
    pose = Rigid3d.from_matrix(matrix)
    np.testing.assert_allclose(pose.rotation @ pose.rotation.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(pose.rotation) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(pose.rotation, rotation, atol=1e-3)
    np.testing.assert_array_equal(pose.translation, t)
    # The nearest rotation: the polar factor of the SVD, closer than the true rotation.
    assert np.linalg.norm(pose.rotation - noisy) <= np.linalg.norm(rotation - noisy)
    np.testing.assert_allclose(pose.inverse().transform(pose.transform(t)), t, atol=1e-12)
    # 3x4 works the same; snap=False keeps R as given; the input is not aliased.
    np.testing.assert_array_equal(Rigid3d.from_matrix(matrix[:3]).rotation, pose.rotation)
    raw = Rigid3d.from_matrix(matrix, snap=False)
    np.testing.assert_array_equal(raw.rotation, noisy)
    matrix[:3, 3] = 0
    np.testing.assert_array_equal(raw.translation, t)
    # A reflection becomes the nearest proper rotation (det +1), never a mirror.
    mirror = Rigid3d.from_matrix(np.c_[np.diag([1.0, 1.0, -1.0]), np.zeros(3)])
    assert np.linalg.det(mirror.rotation) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="3x4 or 4x4"):
        Rigid3d.from_matrix(np.eye(3))


def test_rotation_angle():
    a = Rigid3d()
    b = Rigid3d.from_quat_wxyz([np.cos(np.radians(5)), 0, np.sin(np.radians(5)), 0], [0, 0, 0])
    assert rotation_angle_deg(a, b) == pytest.approx(10.0)


def test_camera_pixel_convention_and_distortion(rng):
    cam = Camera("SIMPLE_RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.05))
    # A point on the optical axis lands on the principal point; in hloc's convention (centre
    # of the top-left pixel = (0, 0)) that is cx - 0.5.
    np.testing.assert_allclose(cam.project(np.array([[0, 0, 1.0]])), [[319.5, 239.5]])
    pts = np.c_[rng.uniform(-0.5, 0.5, (20, 2)), np.ones(20)]
    pix = cam.project(pts * rng.uniform(1, 5, (20, 1)))
    np.testing.assert_allclose(cam.bearings(pix), pts[:, :2], atol=1e-9)
    # Distortion is undone: ignoring it would be off by far more.
    naive = (pix + 0.5 - [320, 240]) / 500
    assert np.abs(naive - pts[:, :2]).max() > 1e-3


@pytest.mark.parametrize(
    "model, params, msg",
    [
        ("PINHOLE", (500, 500, 320, float("nan")), "non-finite"),
        ("PINHOLE", (500, 320, 240), "takes 4 parameters"),
        ("NOT_A_MODEL", (1, 2, 3), "unknown camera model"),
        ("INVALID", (1, 2, 3), "unknown camera model"),
        ("SIMPLE_RADIAL", (0, 320, 240, 0.01), "focal length f must be > 0, got 0"),
        ("SIMPLE_PINHOLE", (-50, 320, 240), "focal length f must be > 0, got -50"),
        ("PINHOLE", (500, -0.0, 320, 240), "focal length fy must be > 0, got -0"),
        ("OPENCV", (-1, 500, 320, 240, 0, 0, 0, 0), "focal length fx must be > 0"),
        ("PINHOLE", (500, 500, float("inf"), 240), "non-finite camera parameter cx = inf"),
        # a distortion that folds the image: its corners do not come back through undistortion
        ("SIMPLE_RADIAL", (500, 320, 240, 1e30), "k = 1e\\+30\\) does not map the image's"),
        ("SIMPLE_RADIAL", (500, 320, 240, -2.0), "does not map the image's corners back"),
        ("OPENCV", (500, 500, 320, 240, -5, 0, 0, 0), "does not map the image's corners back"),
    ],
)
def test_camera_rejects_bad_intrinsics(model, params, msg):
    with pytest.raises(ValueError, match=msg):
        Camera(model, 640, 480, params)


@pytest.mark.parametrize("model, params", [
    ("SIMPLE_RADIAL", (500, 320, 240, 0.3)), ("SIMPLE_RADIAL", (500, 320, 240, -0.2)),
    ("RADIAL", (500, 320, 240, -0.3, 0.1)),
    ("OPENCV", (500, 500, 320, 240, 0.1, -0.05, 1e-3, 1e-3)),
])
def test_camera_accepts_real_distortions(model, params):
    Camera(model, 640, 480, params)


@pytest.mark.parametrize("model", [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"])
def test_camera_focal_lengths_come_from_pycolmap(model):
    """Every model's focal lengths must be positive and its principal point inside the image;
    its other parameters may change sign."""
    reference = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.__members__[model],
                                                     500.0, 640, 480)
    params = list(reference.params)
    names = [n.strip() for n in reference.params_info.split(",")]
    Camera(model, 640, 480, params)
    for i in range(len(params)):
        changed = [-p if j == i else p for j, p in enumerate(params)]
        if i in reference.focal_length_idxs():
            with pytest.raises(ValueError, match="focal length"):
                Camera(model, 640, 480, changed)
        elif names[i] in ("cx", "cy"):
            with pytest.raises(ValueError, match="principal point"):
                Camera(model, 640, 480, changed)
        else:
            Camera(model, 640, 480, changed)


@pytest.mark.parametrize("params, message", [
    ((1e-3, 320, 240), "focal length f = 0.001 px is implausible"),
    ((1e9, 320, 240), "implausible for a 640x480 image"),
    ((500, 700, 240), "principal point cx = 700 lies outside"),
    ((500, 320, -1), "principal point cy = -1 lies outside"),
])
def test_camera_refuses_implausible_calibrations(params, message):
    with pytest.raises(ValueError, match=message):
        Camera("SIMPLE_PINHOLE", 640, 480, params)
    Camera("SIMPLE_PINHOLE", 640, 480, (100, 0, 480))  # wide, principal point on the border


@pytest.mark.parametrize("size", [(0, 480), (640, -1), (10**20, 480)])
def test_camera_rejects_bad_image_size(size):
    with pytest.raises(ValueError, match="invalid image size"):
        Camera("PINHOLE", *size, (500, 500, 320, 240))


def test_camera_round_trip_pycolmap():
    cam = Camera("OPENCV", 100, 80, (90, 91, 50, 40, 0.01, -0.02, 0.001, 0.002))
    assert Camera.from_pycolmap(cam.to_pycolmap()) == cam
    assert isinstance(cam.to_pycolmap(), pycolmap.Camera)


def test_camera_tokens_round_trip_exactly():
    """One writer and one reader of the ``MODEL W H params`` line (query lists, map.h5,
    sample caches): repr floats come back bit-identical."""
    import pytest

    cam = Camera("SIMPLE_RADIAL", 1919, 1079, (1847.5312345678901, 959.5, 539.5, -0.0353))
    assert cam.to_tokens()[:3] == ["SIMPLE_RADIAL", "1919", "1079"]
    assert Camera.from_tokens(cam.to_tokens()) == cam
    with pytest.raises(ValueError):
        Camera.from_tokens(["PINHOLE", "100"])
    with pytest.raises(ValueError):
        Camera.from_tokens(["PINHOLE", "wide", "100", "1", "1", "50", "50"])
