"""Stage 5 — camera pose from 2D-3D matches: P3P/AP3P-RANSAC, then Levenberg-Marquardt.

Keypoints are undistorted with the query camera into normalised coordinates first, so
OpenCV runs with K = I and no distortion (as the DGC-GNN evaluation does) and the pixel
threshold is divided by the mean focal length. ``solver="pycolmap"`` uses COLMAP's
LO-RANSAC + refinement on the raw keypoints with the full camera model instead.
RANSAC is seeded per query, so repeated runs give identical poses.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from typing import Literal

import cv2
import numpy as np
import pycolmap

from .errors import DgclocError
from .geometry import Camera, Rigid3d
from .options import (
    COUNT,
    NON_NEGATIVE_INT,
    POSITIVE,
    PROBABILITY_OPEN,
    Bounds,
    bounded,
    check_fields,
)

MIN_MATCHES = 4


SOLVERS = ("opencv", "pycolmap")
METHODS = ("ap3p", "p3p")


@dataclass(frozen=True)
class PnPConfig:
    solver: Literal["opencv", "pycolmap"] = "opencv"
    method: Literal["ap3p", "p3p"] = "ap3p"
    max_error_px: float | None = bounded(12.0, POSITIVE)
    # Threshold on the z=1 plane; used instead of max_error_px when set (DGC-GNN: 0.001).
    max_error_normalized: float | None = bounded(None, POSITIVE)
    iterations: int = bounded(10_000, COUNT)
    confidence: float = bounded(0.9999, PROBABILITY_OPEN)
    refine: bool = True
    seed: int = bounded(0, NON_NEGATIVE_INT)
    min_inliers: int = bounded(MIN_MATCHES, Bounds(low=MIN_MATCHES, integer=True))

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise DgclocError(f"--solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.method not in METHODS:
            raise DgclocError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.max_error_px is None and self.max_error_normalized is None:
            raise DgclocError("give a RANSAC threshold (--max-error-px)")
        check_fields(self)

    def threshold_normalized(self, camera: Camera) -> float:
        if self.max_error_normalized is not None:
            return self.max_error_normalized
        return float(self.max_error_px) / camera.mean_focal

    def threshold_px(self, camera: Camera) -> float:
        if self.max_error_px is not None:
            return self.max_error_px
        return float(self.max_error_normalized) * camera.mean_focal


confs: dict[str, PnPConfig] = {
    # Robust default for localization with any matcher.
    "default": PnPConfig(),
    # The DGC-GNN / GoMatch evaluation protocol (spec §4.1).
    "dgcgnn": PnPConfig(
        max_error_px=None, max_error_normalized=0.001, iterations=1000, confidence=0.99
    ),
    # hloc's localize_sfm: pycolmap LO-RANSAC, 12 px.
    "hloc": PnPConfig(solver="pycolmap", max_error_px=12.0),
}


@dataclass
class PoseResult:
    """Outcome of one query; ``cam_from_world`` is None when localization failed."""

    name: str
    cam_from_world: Rigid3d | None
    num_matches: int
    num_inliers: int
    inlier_mask: np.ndarray
    time_s: float
    failure: str | None = None

    @property
    def success(self) -> bool:
        return self.cam_from_world is not None

    def log_record(self) -> dict:
        return {
            "name": self.name,
            "success": self.success,
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "time_s": round(self.time_s, 6),
            "failure": self.failure,
            "cam_from_world": None
            if self.cam_from_world is None
            else {
                "qvec_wxyz": self.cam_from_world.quat_wxyz.tolist(),
                "tvec": self.cam_from_world.translation.tolist(),
            },
        }


def _fail(name: str, n: int, start: float, reason: str) -> PoseResult:
    return PoseResult(name, None, n, 0, np.zeros(n, bool), time.perf_counter() - start, reason)


def _opencv(bearings, points3d, camera, conf):
    flags = {"ap3p": cv2.SOLVEPNP_AP3P, "p3p": cv2.SOLVEPNP_P3P}[conf.method]
    cv2.setRNGSeed(conf.seed)
    obj = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(bearings, dtype=np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, np.eye(3), None,
        iterationsCount=conf.iterations,
        reprojectionError=conf.threshold_normalized(camera),
        confidence=conf.confidence,
        flags=flags,
    )
    if not ok or inliers is None or not np.all(np.isfinite(tvec)):
        return None
    inliers = inliers.ravel()
    if conf.refine and len(inliers) >= MIN_MATCHES:
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], np.eye(3), None, rvec, tvec)
    mask = np.zeros(len(points3d), bool)
    mask[inliers] = True
    return Rigid3d(cv2.Rodrigues(rvec)[0], tvec.ravel()), mask


def _pycolmap(keypoints, points3d, camera, conf):
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = conf.threshold_px(camera)
    est.ransac.confidence = conf.confidence
    est.ransac.max_num_trials = conf.iterations
    est.ransac.random_seed = conf.seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = False
    ref.refine_extra_params = False
    args = (np.asarray(keypoints, np.float64) + 0.5,  # COLMAP's pixel convention
            np.asarray(points3d, np.float64), camera.to_pycolmap(), est)
    if conf.refine:
        ret = pycolmap.estimate_and_refine_absolute_pose(*args, ref)
    else:
        ret = pycolmap.estimate_absolute_pose(*args)
    if ret is None:
        return None
    return Rigid3d.from_pycolmap(ret["cam_from_world"]), np.asarray(ret["inlier_mask"], bool)


def estimate_pose(
    name: str,
    keypoints: np.ndarray,
    points3d: np.ndarray,
    camera: Camera,
    conf: PnPConfig = PnPConfig(),
) -> PoseResult:
    """Pose of one query from matched keypoints (pixels) and 3D points (world)."""
    start = time.perf_counter()
    n = len(keypoints)
    if len(points3d) != n:
        raise ValueError("keypoints and points3d must have the same length")
    if n < MIN_MATCHES:
        return _fail(name, n, start, f"only {n} matches (need {MIN_MATCHES})")
    if conf.solver == "opencv":
        out = _opencv(camera.bearings(keypoints), points3d, camera, conf)
    elif conf.solver == "pycolmap":
        out = _pycolmap(keypoints, points3d, camera, conf)
    else:
        raise DgclocError(f"unknown PnP solver {conf.solver!r}")
    if out is None:
        return _fail(name, n, start, "RANSAC found no pose")
    cam_from_world, mask = out
    if mask.sum() < conf.min_inliers:
        return _fail(name, n, start, f"only {int(mask.sum())} inliers")
    return PoseResult(name, cam_from_world, n, int(mask.sum()), mask, time.perf_counter() - start)


def configure(base: str | PnPConfig = "default", **overrides) -> PnPConfig:
    conf = confs[base] if isinstance(base, str) else base
    return replace(conf, **{k: v for k, v in overrides.items() if v is not None})


def describe(conf: PnPConfig) -> dict:
    return asdict(conf)
