"""The one RGB-D stack: calibration, frames, pose and depth readers, back-projection.

Both users of RGB-D frames go through this module, so a keypoint gets the same 3D point in
each: the depth route of the benchmark (:func:`build_depth_map`, 7Scenes maps as GoMatch and
so DGC-GNN build them, spec/dgcgnn.md §5.2) and the RGB-D training samples
(:mod:`dgcloc.training.rgbd_samples`). No SfM, no tracks: for every keypoint of a colour
image

1. map the colour pixel into the (unregistered) depth image with the homography
   H = K_d · K_c⁻¹ (7Scenes: Kinect depth f = 585, colour f = 525; both cameras share the
   centre);
2. read the depth at the **truncated** integer depth pixel (GoMatch's ``int()``), mm → m;
   drop keypoints outside the depth image, depth 0 (no return), 65535 (saturated / invalid)
   and depths beyond ``max_depth_m`` (10 m: 7Scenes rooms are smaller; GoMatch only drops
   > 1000 m, so its 65535 = 65.5 m points survive there);
3. back-project X_c = d · K_c⁻¹ [u, v, 1] (identical to d · K_d⁻¹ H [u, v, 1]) and move it
   to the world with the frame's pose, X_w = world_from_cam · X_c.

Every point is observed by exactly one frame, on exactly its keypoint: projecting it with
the frame's colour camera gives the keypoint back (alignment error 0).

**Pixel convention (one for every K here).** :class:`RGBDCalibration` holds K_c and K_d in
the *keypoint* convention, (0, 0) = centre of the top-left pixel, which is the convention of
OpenCV's and dgcloc's keypoints. That is what GoMatch does (spec §5.2): K_c⁻¹ and H are
applied to the detector's keypoint coordinates as they are. So 7Scenes' colour principal
point (310, 234) is (310.5, 234.5) in COLMAP's convention (pixel corner at 0); the COLMAP
cameras (:meth:`RGBDCalibration.color_camera`, :meth:`~RGBDCalibration.depth_camera`) add
that 0.5 and nothing else does. ScanNet's intrinsic matrices are read in the same convention
(its own tools back-project integer pixel indices with K).

**Depth lookup (one rule, :func:`lookup`).** ``depth[int(v_d), int(u_d)]`` as GoMatch reads
it. In the keypoint convention that is the pixel whose centre is at, or up to one pixel
above-left of, (u_d, v_d): half a pixel off on average, which is GoMatch's rule and is kept so
that the points are GoMatch's. A point back-projected from that reading reprojects to
(u_d, v_d) and so reads the same pixel again (tests/test_rgbd_convention.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from rich.progress import track

from ..errors import DgclocError
from ..features import detector_of
from ..geometry import Camera, Rigid3d
from ..io.features import features_provenance, read_features
from ..scene_map import SceneMap
from .model_arrays import ModelArrays


def _k(focal: tuple[float, float], pp: tuple[float, float]) -> np.ndarray:
    return np.array([[focal[0], 0, pp[0]], [0, focal[1], pp[1]], [0, 0, 1.0]])


@dataclass(frozen=True)
class RGBDCalibration:
    """Pinhole colour and depth cameras of an RGB-D sensor (shared centre), keypoint convention.

    Focal lengths are (fx, fy); principal points have (0, 0) at the centre of the top-left
    pixel (module docstring). Depth maps store ``depth_per_metre`` units per metre.
    """

    color_focal: tuple[float, float] = (525.0, 525.0)
    color_pp: tuple[float, float] = (310.0, 234.0)
    depth_focal: tuple[float, float] = (585.0, 585.0)
    depth_pp: tuple[float, float] = (320.0, 240.0)
    width: int = 640
    height: int = 480
    depth_width: int = 640
    depth_height: int = 480
    depth_per_metre: float = 1000.0
    invalid_depth: tuple[int, ...] = (0, 65535)
    max_depth_m: float = 10.0

    @property
    def k_color(self) -> np.ndarray:
        return _k(self.color_focal, self.color_pp)

    @property
    def k_depth(self) -> np.ndarray:
        return _k(self.depth_focal, self.depth_pp)

    @property
    def color_to_depth(self) -> np.ndarray:
        """Homography K_d · K_c⁻¹ from colour to depth pixels."""
        return self.k_depth @ np.linalg.inv(self.k_color)

    def color_camera(self) -> Camera:
        """The colour camera in COLMAP's convention (principal point + 0.5)."""
        return _colmap_camera(self.color_focal, self.color_pp, self.width, self.height)

    def depth_camera(self) -> Camera:
        """The depth camera in COLMAP's convention (principal point + 0.5)."""
        return _colmap_camera(self.depth_focal, self.depth_pp, self.depth_width,
                              self.depth_height)


def _colmap_camera(focal, pp, width: int, height: int) -> Camera:
    return Camera("PINHOLE", width, height, (*focal, pp[0] + 0.5, pp[1] + 0.5))


# GoMatch's 7Scenes intrinsics as transcribed in spec/dgcgnn.md §5.2.
GOMATCH_7SCENES = RGBDCalibration()
# The "principal point at the image centre" calibration (MSR, kapture, DSAC*, Sattler's
# 7Scenes SfM models: PINHOLE 525 525 320 240 in COLMAP's convention).
CENTRED_7SCENES = RGBDCalibration(color_pp=(319.5, 239.5))


@dataclass(frozen=True)
class RGBDFrame:
    """A colour image with its depth map, ground-truth pose and calibration.

    ``name`` is the colour image relative to the image root (the key in features.h5 and in
    pair files); frames of different ``scene`` share no world frame.
    """

    name: str
    color_path: Path
    depth_path: Path
    cam_from_world: Rigid3d
    calibration: RGBDCalibration = GOMATCH_7SCENES
    scene: str = ""


@dataclass
class FramePoints:
    """The back-projected keypoints of one frame and why the others were dropped."""

    keypoint_index: np.ndarray  # (n,) ascending
    xyz: np.ndarray  # (n, 3) world
    depth_m: np.ndarray  # (n,)
    counts: dict[str, int] = field(default_factory=dict)


def read_pose(path: Path) -> Rigid3d | None:
    """``cam_from_world`` of a ``pose.txt`` (4×4 camera→world, the 7Scenes and ScanNet
    format), its rotation snapped onto SO(3); None if it holds inf/nan (ScanNet's invalid
    frames)."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("pose file not found", path)
    try:
        matrix = np.array([[float(v) for v in line.split()]
                           for line in path.read_text().splitlines() if line.strip()])
    except ValueError:
        raise DgclocError("pose file must hold a 4x4 matrix of numbers", path) from None
    if matrix.shape != (4, 4):
        raise DgclocError(f"pose file must hold a 4x4 matrix, got shape {matrix.shape}", path)
    if not np.all(np.isfinite(matrix)):
        return None
    if not np.allclose(matrix[3], [0, 0, 0, 1]) or abs(np.linalg.det(matrix[:3, :3]) - 1) > 0.01:
        raise DgclocError("pose is not a rigid camera-to-world matrix", path)
    return Rigid3d.from_matrix(matrix).inverse()


def read_depth(path: Path, calib: RGBDCalibration) -> np.ndarray:
    """The raw 16-bit depth map of the calibrated size, or a one-line error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("depth map not found", path)
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise DgclocError("cannot read depth map", path)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise DgclocError(f"depth map must be single-channel 16-bit, got {depth.dtype} "
                          f"with shape {depth.shape}", path)
    if depth.shape != (calib.depth_height, calib.depth_width):
        raise DgclocError(f"depth map is {depth.shape[1]}x{depth.shape[0]}, expected "
                          f"{calib.depth_width}x{calib.depth_height}", path)
    return depth


def depth_in_metres(raw: np.ndarray, calib: RGBDCalibration) -> np.ndarray:
    """Raw depth values in metres, 0 where invalid (``invalid_depth``, beyond ``max_depth_m``)."""
    metres = np.asarray(raw) / calib.depth_per_metre
    invalid = np.isin(raw, calib.invalid_depth) | (metres > calib.max_depth_m)
    return np.where(invalid, 0.0, metres)


def lookup(image: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values, inside) of ``image`` at the truncated pixels of ``uv`` (GoMatch's ``int()``,
    module docstring); values are 0 outside the image."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    h, w = image.shape[:2]
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
    col = np.where(inside, uv[:, 0], 0).astype(np.int64)
    row = np.where(inside, uv[:, 1], 0).astype(np.int64)
    return np.where(inside, image[row, col], 0), inside


def backproject(pixels: np.ndarray, depth_m: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Camera-frame points d · K⁻¹ [u, v, 1] of pixels (keypoint convention) at depths d."""
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    rays = np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(k).T
    return rays * np.asarray(depth_m, np.float64)[:, None]


def project(points_cam: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Pixels (keypoint convention) of camera-frame points in front of the camera."""
    uvw = np.asarray(points_cam, np.float64).reshape(-1, 3) @ k.T
    return uvw[:, :2] / uvw[:, 2:]


def backproject_keypoints(
    keypoints: np.ndarray, depth: np.ndarray, world_from_cam: Rigid3d, calib: RGBDCalibration
) -> FramePoints:
    """World points of the keypoints that have a valid raw ``depth`` (module docstring)."""
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    uvw = np.c_[kp, np.ones(len(kp))] @ calib.color_to_depth.T
    raw, inside = lookup(depth, uvw[:, :2] / uvw[:, 2:])
    metres = depth_in_metres(raw, calib)
    invalid = inside & np.isin(raw, calib.invalid_depth)
    too_far = inside & ~invalid & (raw / calib.depth_per_metre > calib.max_depth_m)
    index = np.flatnonzero(inside & (metres > 0))
    z = metres[index]
    counts = {
        "keypoints": len(kp),
        "outside_depth_image": int((~inside).sum()),
        **{f"depth_{v}": int((inside & (raw == v)).sum()) for v in calib.invalid_depth},
        "beyond_max_depth": int(too_far.sum()),
        "points": len(index),
    }
    xyz = world_from_cam.transform(backproject(kp[index], z, calib.k_color))
    return FramePoints(index, xyz, z, counts)


def build_depth_map(
    frames: Sequence[RGBDFrame], feature_path: Path, progress: bool = False
) -> SceneMap:
    """A :class:`SceneMap` of per-frame depth points on the frames' keypoints (depth route)."""
    frames = sorted(frames, key=lambda f: f.name)
    if not frames:
        raise DgclocError("no database frames for the depth map")
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        raise DgclocError("duplicate database frame names")
    kp_idx, xyz, rgb, qvecs, tvecs = [], [], [], [], []
    for frame in track(frames, description="depth map", disable=not progress):
        calib = frame.calibration
        features = read_features(feature_path, frame.name, with_descriptors=False)
        if tuple(features.image_size) != (calib.width, calib.height):
            raise DgclocError(
                f"image {frame.name!r} is {features.image_size[0]}x{features.image_size[1]}, "
                f"the calibration is for {calib.width}x{calib.height}", feature_path)
        depth = read_depth(frame.depth_path, calib)
        points = backproject_keypoints(
            features.keypoints, depth, frame.cam_from_world.inverse(), calib)
        kp_idx.append(points.keypoint_index)
        xyz.append(points.xyz)
        rgb.append(features.colors[points.keypoint_index])
        qvecs.append(frame.cam_from_world.quat_wxyz)
        tvecs.append(frame.cam_from_world.translation)
    per_frame = np.array([len(k) for k in kp_idx], dtype=np.int64)
    n_points = int(per_frame.sum())
    offsets = np.concatenate([[0], np.cumsum(per_frame)]).astype(np.int64)
    return SceneMap(
        point_ids=np.arange(1, n_points + 1, dtype=np.int64),
        xyz=np.concatenate(xyz).reshape(-1, 3),
        rgb=np.concatenate(rgb).reshape(-1, 3).astype(np.uint8),
        track_offsets=np.arange(n_points + 1, dtype=np.int64),
        track_image=np.repeat(np.arange(len(frames)), per_frame).astype(np.int64),
        image_names=names,
        cameras=[f.calibration.color_camera() for f in frames],
        cam_from_world_q=np.array(qvecs),
        cam_from_world_t=np.array(tvecs),
        obs_offsets=offsets,
        obs_keypoint=np.concatenate(kp_idx).astype(np.int64),
        obs_point=np.arange(n_points, dtype=np.int64),
        obs_align_error=np.zeros(n_points, np.float32),
        n_model_observations=n_points,
        detector=detector_of(features_provenance(feature_path).settings),
    )


def scene_map_to_model(scene_map: SceneMap, feature_path: Path) -> ModelArrays:
    """The map's keypoint-aligned observations as a COLMAP model.

    For a depth map this is the whole map, and ``dgcloc map`` / ``pipeline.run`` on the
    written model rebuild it exactly (each point projects onto its own keypoint). 2D points
    are the observed keypoints + 0.5 (COLMAP's pixel convention).
    """
    camera_ids: dict[Camera, int] = {}
    for cam in scene_map.cameras:
        camera_ids.setdefault(cam, len(camera_ids) + 1)
    kp_xy = []
    for i, name in enumerate(scene_map.image_names):
        keypoints = read_features(feature_path, name, with_descriptors=False).keypoints
        kp_xy.append(keypoints[scene_map.observations(i)[0]].astype(np.float64) + 0.5)
    n_images = scene_map.num_images
    return ModelArrays(
        cameras={cid: cam for cam, cid in camera_ids.items()},
        image_ids=np.arange(1, n_images + 1, dtype=np.int64),
        image_names=list(scene_map.image_names),
        image_camera_ids=np.array([camera_ids[c] for c in scene_map.cameras], dtype=np.int64),
        qvec=np.asarray(scene_map.cam_from_world_q, dtype=np.float64).reshape(-1, 4),
        tvec=np.asarray(scene_map.cam_from_world_t, dtype=np.float64).reshape(-1, 3),
        point_ids=scene_map.point_ids,
        xyz=scene_map.xyz,
        rgb=scene_map.rgb,
        error=np.zeros(scene_map.num_points),
        kp_offsets=scene_map.obs_offsets,
        kp_xy=np.concatenate(kp_xy).reshape(-1, 2),
        kp_point=scene_map.obs_point,
    )
