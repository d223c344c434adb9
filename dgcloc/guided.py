"""Pose-guided matching: the descriptor-free second pass of a localizer.

A first pose from the matcher's correspondences projects the map points that the retrieved
database images see into the query; each projected point is paired with the query keypoint
nearest to it (and of a similar colour) within a search radius, and the pose is estimated
again from those pairs. The radius shrinks each round, as in the guided matching of
feature-based localizers, so that a roughly right pose is pulled onto the many map points
the matcher missed.

A pairing by proximity is an inlier of the pose that made it by construction, so a wrong
first pose also collects pairs: as many as chance puts keypoints near its projections, which
falls with the search area (the square of the radius). A right pose keeps its pairs as the
radius shrinks, because real corners project onto detected ones. The pass therefore counts,
at its last radius and pose, the pairs that chance alone gives (the keypoints shifted by a few
radii, where no real pair can be: :func:`chance_pairs`), and confirms the pose only when its
inliers are ``min_lift`` times that.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .geometry import Camera, Rigid3d
from .options import COUNT, POSITIVE, bounded, check_fields
from .pnp import PnPConfig, PoseResult, estimate_pose
from .scene_map import SceneMap

NEIGHBOURS = 4  # projected points considered per keypoint before the colour test
CONTROL_SHIFT = 4.0  # radii by which the chance control moves the keypoints


@dataclass(frozen=True)
class GuidedConfig:
    # search radius per round, in pixels; each round's RANSAC threshold is its radius
    radii_px: tuple[float, ...] = (24.0, 12.0, 6.0, 3.0)
    # RGB distance (0-255 units) above which a keypoint and a point never pair
    max_color_distance: float = bounded(40.0, POSITIVE)
    # a confirmed pose has this many times the last round's chance pairs as inliers
    min_lift: float = bounded(3.0, POSITIVE)
    min_inliers: int = bounded(12, COUNT)

    def __post_init__(self) -> None:
        check_fields(self)
        radii = np.asarray(self.radii_px, float)
        if len(radii) == 0 or not np.all(radii > 0) or np.any(np.diff(radii) > 0):
            raise ValueError(f"guided radii must be positive and shrinking, got {self.radii_px}")


@dataclass(frozen=True)
class GuidedMatches:
    """Query keypoint ↔ map point pairs found near the projections of one pose."""

    keypoint_index: np.ndarray  # (K,) int64
    point_index: np.ndarray  # (K,) int64 into the map's points

    def __len__(self) -> int:
        return len(self.keypoint_index)


def visible_points(scene_map: SceneMap, db_images: np.ndarray) -> np.ndarray:
    """Map points (indices) whose track lists one of the retrieved images ``db_images``."""
    if len(db_images) == 0:
        return np.zeros(0, np.int64)
    entry_point = np.repeat(np.arange(scene_map.num_points), np.diff(scene_map.track_offsets))
    return np.unique(entry_point[np.isin(scene_map.track_image, db_images)])


def match_near_projections(keypoints: np.ndarray, colors: np.ndarray, camera: Camera,
                           cam_from_world: Rigid3d, xyz: np.ndarray, rgb: np.ndarray,
                           radius: float, max_color_distance: float) -> GuidedMatches:
    """Each projected point pairs with its best keypoint within ``radius`` px (cost: pixel
    distance over the radius plus colour distance over its limit); a keypoint keeps its
    best point. ``xyz``/``rgb`` are the candidate points; indices returned are into them."""
    empty = GuidedMatches(np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(keypoints) == 0 or len(xyz) == 0:
        return empty
    cam = cam_from_world.transform(xyz)
    front = np.flatnonzero(cam[:, 2] > 1e-6)
    if len(front) == 0:
        return empty
    pix = camera.project(cam[front])
    inside = ((pix[:, 0] > -radius) & (pix[:, 0] < camera.width + radius)
              & (pix[:, 1] > -radius) & (pix[:, 1] < camera.height + radius))
    front, pix = front[inside], pix[inside]
    if len(front) == 0:
        return empty
    k = min(NEIGHBOURS, len(front))
    dist, near = cKDTree(pix).query(keypoints, k=k, distance_upper_bound=radius)
    dist, near = dist.reshape(len(keypoints), k), near.reshape(len(keypoints), k)
    found = near < len(front)
    point = front[np.where(found, near, 0)]
    color = np.linalg.norm(colors[:, None, :].astype(float) - rgb[point].astype(float), axis=-1)
    cost = np.where(found & (color <= max_color_distance),
                    dist / radius + color / max_color_distance, np.inf)
    best = np.argmin(cost, axis=1)
    rows = np.flatnonzero(np.isfinite(cost[np.arange(len(keypoints)), best]))
    kp, pt = rows, point[rows, best[rows]]
    c = cost[rows, best[rows]]
    order = np.lexsort((c, pt))  # per point, its cheapest keypoint first
    kp, pt = kp[order], pt[order]
    first = np.ones(len(pt), bool)
    first[1:] = pt[1:] != pt[:-1]
    return GuidedMatches(kp[first].astype(np.int64), pt[first].astype(np.int64))


def chance_pairs(keypoints: np.ndarray, colors: np.ndarray, camera: Camera,
                 cam_from_world: Rigid3d, xyz: np.ndarray, rgb: np.ndarray, radius: float,
                 max_color_distance: float) -> float:
    """The pairs chance gives at this density: the mean count with the keypoints shifted by
    ``CONTROL_SHIFT`` radii in four diagonal directions, where no real pair can be."""
    shifts = CONTROL_SHIFT * radius * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    return float(np.mean([len(match_near_projections(keypoints + d, colors, camera,
                                                     cam_from_world, xyz, rgb, radius,
                                                     max_color_distance)) for d in shifts]))


@dataclass
class GuidedResult:
    """The pass's pose (or its failure), its last pairs and what chance would give there."""

    pose: PoseResult
    matches: GuidedMatches
    pairs_per_round: list[int]
    chance_inliers: float

    @property
    def lift(self) -> float:
        """Inliers of the last round over the pairs chance would give at its radius."""
        return self.pose.num_inliers / max(self.chance_inliers, 1.0)


def guided_pass(name: str, keypoints: np.ndarray, colors: np.ndarray, camera: Camera,
                scene_map: SceneMap, db_images: np.ndarray, first: Rigid3d,
                pnp: PnPConfig, conf: GuidedConfig = GuidedConfig()) -> GuidedResult:
    """Re-match near the projections of ``first`` and re-estimate, once per radius."""
    candidates = visible_points(scene_map, db_images)
    xyz, rgb = scene_map.xyz[candidates], scene_map.rgb[candidates]
    pose, pairs = first, []
    for radius in conf.radii_px:  # at least one (GuidedConfig checks)
        found = match_near_projections(keypoints, colors, camera, pose, xyz, rgb, radius,
                                       conf.max_color_distance)
        matches = GuidedMatches(found.keypoint_index, candidates[found.point_index])
        pairs.append(len(matches))
        result = estimate_pose(name, keypoints[matches.keypoint_index],
                               scene_map.xyz[matches.point_index], camera,
                               replace(pnp, max_error_px=radius, max_error_normalized=None))
        if not result.success:
            break
        pose = result.cam_from_world
    chance = chance_pairs(keypoints, colors, camera, pose, xyz, rgb, conf.radii_px[-1],
                          conf.max_color_distance)
    guided = GuidedResult(result, matches, pairs, chance)
    if result.success and (result.num_inliers < conf.min_inliers or guided.lift < conf.min_lift):
        guided.pose = replace(  # no estimate: an unconfirmed pose is a failure, not a guess
            result, cam_from_world=None, rejected_pose=None,
            failure=f"the guided pass did not confirm the pose ({result.num_inliers} inliers, "
                    f"{guided.lift:.1f}x the {chance:.0f} pairs of chance)")
    return guided
