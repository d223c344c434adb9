"""Depth route: each database frame's 3D points from its own depth at its own keypoints.

This is how GoMatch (and so DGC-GNN) builds 7Scenes maps (spec/dgcgnn.md §5.2): no SfM, no
tracks. For every keypoint of a db colour image:

1. map the colour pixel into the (unregistered) depth image with the homography
   H = K_d · K_c⁻¹ (Kinect depth f = 585, colour f = 525);
2. read the depth at the **truncated** integer depth pixel, mm → m; drop keypoints outside
   the depth image, depth 0 (no return), 65535 (saturated / invalid) and depths beyond
   ``max_depth_m`` (10 m: 7Scenes rooms are smaller; GoMatch only drops > 1000 m, so its
   65535 = 65.5 m points survive there);
3. back-project X_c = d · K_c⁻¹ [u, v, 1] (identical to d · K_d⁻¹ H [u, v, 1]) and move it
   to the world with the frame's pose, X_w = world_from_cam · X_c.

Every point gets a fresh id and is observed by exactly one frame, on exactly its keypoint:
projecting it with the frame's colour camera gives the keypoint back (alignment error 0).
Its colour is the keypoint's colour in ``features.h5`` (the nearest pixel of the db colour
image). K matrices here are in the keypoint convention ((0, 0) = centre of the top-left
pixel) that GoMatch's OpenCV keypoints use; the COLMAP camera adds 0.5 to the principal
point.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from rich.progress import track

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..io.features import read_features
from ..scene_map import SceneMap
from .nvm import ModelArrays


@dataclass(frozen=True)
class RGBDCalibration:
    """Pinhole colour and depth cameras of an unregistered RGB-D sensor (shared centre)."""

    color_focal: float = 525.0
    color_pp: tuple[float, float] = (310.0, 234.0)
    depth_focal: float = 585.0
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
        f, (cx, cy) = self.color_focal, self.color_pp
        return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])

    @property
    def k_depth(self) -> np.ndarray:
        f, (cx, cy) = self.depth_focal, self.depth_pp
        return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])

    @property
    def color_to_depth(self) -> np.ndarray:
        """Homography K_d · K_c⁻¹ from colour to depth pixels."""
        return self.k_depth @ np.linalg.inv(self.k_color)

    def color_camera(self) -> Camera:
        """The colour camera in COLMAP's convention (principal point + 0.5)."""
        f, (cx, cy) = self.color_focal, self.color_pp
        return Camera("PINHOLE", self.width, self.height, (f, f, cx + 0.5, cy + 0.5))


# GoMatch's 7Scenes intrinsics as transcribed in spec/dgcgnn.md §5.2.
GOMATCH_7SCENES = RGBDCalibration()
# The "principal point at the image centre" calibration (MSR, kapture, DSAC*, Sattler's
# 7Scenes SfM models: PINHOLE 525 525 320 240 in COLMAP's convention).
CENTRED_7SCENES = RGBDCalibration(color_pp=(319.5, 239.5))


@dataclass(frozen=True)
class RGBDFrame:
    """A colour image (name relative to the image root) with its depth map and pose."""

    name: str
    depth_path: Path
    cam_from_world: Rigid3d


@dataclass
class FramePoints:
    """The back-projected keypoints of one frame and why the others were dropped."""

    keypoint_index: np.ndarray  # (n,) ascending
    xyz: np.ndarray  # (n, 3) world
    depth_m: np.ndarray  # (n,)
    counts: dict[str, int] = field(default_factory=dict)


def read_depth(path: Path, calib: RGBDCalibration) -> np.ndarray:
    """A 16-bit depth map of the calibrated size, or a one-line error naming the file."""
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


def backproject_keypoints(
    keypoints: np.ndarray, depth: np.ndarray, world_from_cam: Rigid3d, calib: RGBDCalibration
) -> FramePoints:
    """World points of the keypoints that have a valid depth (see the module docstring)."""
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    uvw = np.c_[kp, np.ones(len(kp))] @ calib.color_to_depth.T
    uv = uvw[:, :2] / uvw[:, 2:]
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < depth.shape[1]) & (
        uv[:, 1] < depth.shape[0])
    col = np.where(inside, uv[:, 0], 0).astype(np.int64)  # truncation, as GoMatch's int()
    row = np.where(inside, uv[:, 1], 0).astype(np.int64)
    raw = np.where(inside, depth[row, col], 0).astype(np.int64)
    invalid = np.isin(raw, calib.invalid_depth) & inside
    metres = raw / calib.depth_per_metre
    too_far = inside & ~invalid & (metres > calib.max_depth_m)
    keep = inside & ~invalid & ~too_far
    index = np.flatnonzero(keep)
    z = metres[index]
    k_inv = np.linalg.inv(calib.k_color)
    points_cam = (np.c_[kp[index], np.ones(len(index))] @ k_inv.T) * z[:, None]
    counts = {
        "keypoints": len(kp),
        "outside_depth_image": int((~inside).sum()),
        **{f"depth_{v}": int((inside & (raw == v)).sum()) for v in calib.invalid_depth},
        "beyond_max_depth": int(too_far.sum()),
        "points": len(index),
    }
    return FramePoints(index, world_from_cam.transform(points_cam), z, counts)


def build_depth_map(
    frames: Sequence[RGBDFrame],
    feature_path: Path,
    calib: RGBDCalibration = GOMATCH_7SCENES,
    progress: bool = False,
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
    camera = calib.color_camera()
    return SceneMap(
        point_ids=np.arange(1, n_points + 1, dtype=np.int64),
        xyz=np.concatenate(xyz).reshape(-1, 3),
        rgb=np.concatenate(rgb).reshape(-1, 3).astype(np.uint8),
        track_offsets=np.arange(n_points + 1, dtype=np.int64),
        track_image=np.repeat(np.arange(len(frames)), per_frame).astype(np.int64),
        image_names=names,
        cameras=[camera] * len(frames),
        cam_from_world_q=np.array(qvecs),
        cam_from_world_t=np.array(tvecs),
        obs_offsets=offsets,
        obs_keypoint=np.concatenate(kp_idx).astype(np.int64),
        obs_point=np.arange(n_points, dtype=np.int64),
        obs_align_error=np.zeros(n_points, np.float32),
        n_model_observations=n_points,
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
