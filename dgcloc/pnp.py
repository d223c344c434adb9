"""PnP for stage 5: camera pose from 2D-3D matches, P3P/AP3P-RANSAC, then refinement.

Keypoints are undistorted with the query camera into normalised coordinates first, so
OpenCV runs with K = I and no distortion (as the DGC-GNN evaluation does) and the pixel
threshold is divided by the mean focal length. ``solver="pycolmap"`` uses COLMAP's
LO-RANSAC + refinement on the raw keypoints with the full camera model instead.
RANSAC is seeded per query, so repeated runs give identical poses. The stage's file work
(matches in, poses out) is :mod:`dgcloc.localize`; the solvers here see arrays only, so the
matching benchmark and the trainer use them too.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import cv2
import numpy as np
import pycolmap

from .confidence import pose_confidence
from .errors import DgclocError
from .geometry import Camera, Rigid3d
from .log import plural
from .options import (
    COUNT,
    NON_NEGATIVE_INT,
    POSITIVE,
    PROBABILITY_OPEN,
    Bounds,
    bounded,
    check_fields,
)
from .verification import Verification, VerifyConfig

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
    # OpenCV: LO-RANSAC (OpenCV's P3P/AP3P minimal solver; every new best hypothesis is
    # refined: inliers re-selected, robust Cauchy least squares, repeated). Off in the paper's
    # protocol ("dgcgnn"): cv2.solvePnPRansac and one LM.
    local_optimization: bool = True
    lo_iterations: int = bounded(10, COUNT)
    lo_loss_scale_px: float = bounded(1.0, POSITIVE)  # Cauchy scale, as COLMAP's refinement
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
    # The DGC-GNN / GoMatch evaluation protocol (spec §4.1): AP3P, 0.001 on the z=1 plane,
    # 1000 iterations, confidence 0.99, one LM on the RANSAC inliers.
    "dgcgnn": PnPConfig(
        max_error_px=None, max_error_normalized=0.001, iterations=1000, confidence=0.99,
        local_optimization=False,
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
    verification: Verification | None = None
    rejected_pose: Rigid3d | None = None  # the estimate that verification refused

    @property
    def success(self) -> bool:
        return self.cam_from_world is not None

    @property
    def estimate(self) -> Rigid3d | None:
        """The RANSAC pose, accepted or not (what hloc-style output would write)."""
        return self.cam_from_world if self.cam_from_world is not None else self.rejected_pose

    def verified(self, conf: VerifyConfig) -> PoseResult:
        """This result under ``conf``: a pose failing it becomes a failure with its reasons."""
        if not conf.enabled or self.verification is None or self.cam_from_world is None:
            return self
        reasons = self.verification.failures(conf)
        if not reasons:
            return self
        return replace(self, cam_from_world=None, rejected_pose=self.cam_from_world,
                       failure="rejected by verification: " + "; ".join(reasons))

    def log_record(self) -> dict:
        return {
            "name": self.name,
            "success": self.success,
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "time_s": round(self.time_s, 6),
            "failure": self.failure,
            "cam_from_world": _pose_record(self.cam_from_world),
            "verification": None if self.verification is None else self.verification.to_dict(),
            "confidence": pose_confidence(self.verification),
            "rejected_cam_from_world": _pose_record(self.rejected_pose),
        }


def localized(results: Sequence[PoseResult]) -> str:
    """``localized 3 of 5 queries``: the line every localization prints of its results."""
    n_ok = sum(r.success for r in results)
    return f"localized {n_ok} of {plural(len(results), 'query', 'queries')}"


def _pose_record(pose: Rigid3d | None) -> dict | None:
    if pose is None:
        return None
    return {"qvec_wxyz": pose.quat_wxyz.tolist(), "tvec": pose.translation.tolist()}


def _fail(name: str, n: int, start: float, reason: str) -> PoseResult:
    return PoseResult(name, None, n, 0, np.zeros(n, bool), time.perf_counter() - start, reason)


def _opencv(bearings, points3d, camera, conf):
    obj = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(bearings, dtype=np.float64).reshape(-1, 1, 2)
    threshold = conf.threshold_normalized(camera)
    if conf.refine and conf.local_optimization:
        scale = conf.lo_loss_scale_px / camera.mean_focal
        return lo_ransac(obj[:, 0], img[:, 0], threshold, scale, conf)
    flags = {"ap3p": cv2.SOLVEPNP_AP3P, "p3p": cv2.SOLVEPNP_P3P}[conf.method]
    cv2.setRNGSeed(conf.seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, np.eye(3), None,
        iterationsCount=conf.iterations,
        reprojectionError=threshold,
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


def _inliers(points3d: np.ndarray, bearings: np.ndarray, rotation: np.ndarray,
             translation: np.ndarray, threshold: float) -> np.ndarray:
    cam = points3d @ rotation.T + translation
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(cam[:, :2] / z[:, None] - bearings, axis=1)
    return (z > 0) & (err < threshold)


def lo_ransac(points3d: np.ndarray, bearings: np.ndarray, threshold: float, loss_scale: float,
              conf: PnPConfig) -> tuple[Rigid3d, np.ndarray] | None:
    """LO-RANSAC with OpenCV's P3P / AP3P minimal solver, on bearings (K = I).

    Each sample of three matches gives up to four poses (``cv2.solveP3P``); a pose with more
    inliers than the best so far is locally optimised (:func:`local_optimization`: inliers
    re-selected, robust Cauchy fit, repeated) before it is compared, as in COLMAP's LO-RANSAC,
    so the winner is the best *refined* hypothesis rather than the best raw sample. Sampling is
    seeded (``conf.seed``) and stops at ``conf.confidence`` or ``conf.iterations``.
    """
    n = len(points3d)
    flags = {"ap3p": cv2.SOLVEPNP_AP3P, "p3p": cv2.SOLVEPNP_P3P}[conf.method]
    rng = np.random.default_rng(conf.seed)
    best: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # rvec, tvec, inliers
    best_count, required, iteration = 0, conf.iterations, 0
    while iteration < min(required, conf.iterations):
        iteration += 1
        sample = rng.choice(n, 3, replace=False)
        try:
            count, rvecs, tvecs = cv2.solveP3P(points3d[sample], bearings[sample], np.eye(3),
                                               None, flags=flags)
        except cv2.error:  # a degenerate sample (repeated or collinear points)
            continue
        for rvec, tvec in zip(rvecs[:count], tvecs[:count], strict=True):
            rotation = cv2.Rodrigues(rvec)[0]
            mask = _inliers(points3d, bearings, rotation, tvec.ravel(), threshold)
            if mask.sum() <= best_count or mask.sum() < MIN_MATCHES:
                continue
            r, t, mask = local_optimization(points3d, bearings, rvec.ravel(), tvec.ravel(),
                                            threshold, loss_scale, conf.lo_iterations, mask)
            if mask.sum() > best_count:
                best, best_count = (r, t, mask), int(mask.sum())
                ratio = best_count / n
                miss = 1.0 - ratio**3
                required = (int(np.ceil(np.log(1 - conf.confidence) / np.log(miss)))
                            if 0 < miss < 1 else iteration)
    if best is None:
        return None
    rvec, tvec, mask = best
    return Rigid3d(cv2.Rodrigues(np.asarray(rvec, np.float64))[0], np.asarray(tvec).ravel()), mask


def _project(params: np.ndarray, points3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projections on the z=1 plane of ``params`` = (rvec, tvec), and their (N, 2, 6)
    Jacobian with respect to the parameters."""
    proj, jac = cv2.projectPoints(points3d.reshape(-1, 1, 3), params[:3], params[3:], np.eye(3),
                                  None)
    return proj.reshape(-1, 2), jac[:, :6].reshape(-1, 2, 6)


def refine_cauchy(points3d: np.ndarray, bearings: np.ndarray, params: np.ndarray, scale: float,
                  max_iterations: int = 50) -> np.ndarray:
    """Levenberg-Marquardt on Σ log(1 + |e_i|² / scale²), e_i the 2D reprojection error of
    match i on the z=1 plane; returns the refined (rvec, tvec).

    The Cauchy loss is applied to each match's whole 2D error, as COLMAP's pose refinement
    does (Ceres applies a loss to a residual block), not to x and y separately: on real
    matches the per-coordinate loss settles on poses up to 3× less precise. Each step is the
    IRLS normal equation of the loss, with weights 1 / (1 + |e_i|² / scale²).
    """
    def evaluate(p):
        proj, jac = _project(p, points3d)
        err = proj - bearings
        r2 = np.einsum("nk,nk->n", err, err) / scale**2
        return err, jac, float(np.log1p(r2).sum()), 1.0 / (1.0 + r2)

    params = np.asarray(params, np.float64).copy()
    err, jac, cost, weight = evaluate(params)
    damping = 1e-4
    for _ in range(max_iterations):
        hessian = np.einsum("n,nkp,nkq->pq", weight, jac, jac)
        gradient = np.einsum("n,nkp,nk->p", weight, jac, err)
        try:
            step = np.linalg.solve(hessian + damping * np.diag(np.diag(hessian)), -gradient)
        except np.linalg.LinAlgError:
            break
        candidate = params + step
        new = evaluate(candidate)
        if new[2] < cost:
            converged = cost - new[2] < 1e-10 * cost or np.linalg.norm(step) < 1e-12
            params, (err, jac, cost, weight) = candidate, new
            damping = max(damping / 10, 1e-12)
            if converged:
                break
        else:
            damping *= 10
            if damping > 1e8:
                break
    return params


def local_optimization(
    points3d: np.ndarray,
    bearings: np.ndarray,
    rvec: np.ndarray,
    tvec: np.ndarray,
    threshold: float,
    loss_scale: float,
    iterations: int,
    mask: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LO-RANSAC-style refinement of a pose on bearings (K = I).

    One LM on the RANSAC inliers leaves the pose pulled by matches anywhere inside the
    (generous) RANSAC threshold. Here the inliers are re-selected under the current pose and the
    pose re-fitted on them with a robust Cauchy loss (:func:`refine_cauchy`, scale
    ``loss_scale``, COLMAP's choice for its refinement), until the inlier set stops changing.
    Returns (rvec, tvec, inliers); the input pose is kept if refitting ever loses support.
    """
    params = np.concatenate([np.ravel(rvec), np.ravel(tvec)]).astype(np.float64)
    best = (params, mask)
    for _ in range(iterations):
        current = best[1]
        if current.sum() < MIN_MATCHES:
            break
        fitted = refine_cauchy(points3d[current], bearings[current], best[0], loss_scale)
        inliers = _inliers(points3d, bearings, cv2.Rodrigues(fitted[:3])[0], fitted[3:],
                           threshold)
        if inliers.sum() < max(MIN_MATCHES, int(0.9 * best[1].sum())):
            break  # the refit lost support: keep what we had
        best = (fitted, inliers)
        if np.array_equal(inliers, current):
            break
    return best[0][:3], best[0][3:], best[1]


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


def configure(base: str | PnPConfig = "default",
              overrides: Mapping[str, Any] | None = None) -> PnPConfig:
    """A preset (a name of :data:`confs`) with the options a user gave (``None`` = not given,
    keep the preset's). A pixel threshold replaces a preset's normalised one (the DGC-GNN
    protocol's), since a threshold is given one way or the other."""
    conf = confs[base] if isinstance(base, str) else base
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    if "max_error_px" in given:
        given = {"max_error_normalized": None, **given}
    return replace(conf, **given)
