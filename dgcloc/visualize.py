"""Pictures of matches: a query image with its 2D-3D matches, inliers green, outliers red.

Each matched keypoint is drawn with a short line to where its 3D point reprojects under the
estimated pose, so a glance shows both which matches RANSAC kept and how well they fit.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .features import read_image_rgb
from .geometry import Camera, Rigid3d
from .io.atomic import atomic_path

INLIER_RGB = (40, 200, 60)
OUTLIER_RGB = (230, 40, 40)


def draw_matches(
    image_rgb: np.ndarray,
    keypoints: np.ndarray,
    inlier_mask: np.ndarray,
    reprojections: np.ndarray | None = None,
    title: str | None = None,
) -> np.ndarray:
    """An RGB image with matched keypoints (and reprojection lines) drawn over it."""
    canvas = (0.6 * image_rgb).astype(np.uint8)  # dim the photo so the matches stand out
    radius = max(2, round(max(canvas.shape[:2]) / 400))
    for draw_inliers in (False, True):  # inliers on top
        sel = np.flatnonzero(inlier_mask == draw_inliers)
        colour = INLIER_RGB if draw_inliers else OUTLIER_RGB
        for i in sel:
            x, y = keypoints[i]
            if reprojections is not None and np.all(np.isfinite(reprojections[i])):
                rx, ry = reprojections[i]
                cv2.line(canvas, (int(x), int(y)), (int(rx), int(ry)), colour, 1, cv2.LINE_AA)
            cv2.circle(canvas, (int(round(x)), int(round(y))), radius, colour, -1, cv2.LINE_AA)
    if title:
        scale = max(canvas.shape[1] / 1200, 0.5)
        cv2.putText(canvas, title, (10, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 255), max(1, int(2 * scale)), cv2.LINE_AA)
    return canvas


def save_match_figure(
    path: Path,
    image_path: Path,
    keypoints: np.ndarray,
    points3d: np.ndarray,
    inlier_mask: np.ndarray,
    camera: Camera,
    cam_from_world: Rigid3d | None,
    title: str | None = None,
) -> Path:
    """Write a PNG of one query's matches (reprojections drawn when a pose exists)."""
    reproj = None
    if cam_from_world is not None and len(points3d):
        points_cam = cam_from_world.transform(points3d)
        reproj = np.full((len(points3d), 2), np.nan)
        front = points_cam[:, 2] > 0
        reproj[front] = camera.project(points_cam[front])
    canvas = draw_matches(read_image_rgb(image_path), keypoints, inlier_mask, reproj, title)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError("PNG encoding failed")
        tmp.write_bytes(buf.tobytes())
    return path
