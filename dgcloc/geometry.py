"""Rigid transforms and cameras, named by their frames as pycolmap does.

A :class:`Rigid3d` called ``cam_from_world`` maps world points into the camera frame:
``x_cam = cam_from_world.rotation @ x_world + cam_from_world.translation``.
Quaternions are stored in the hloc/COLMAP text order ``(w, x, y, z)``; pycolmap's
in-memory order is ``(x, y, z, w)`` and is converted only at the boundary.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import pycolmap


def quat_wxyz_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion in (w, x, y, z) order."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"invalid quaternion {q.tolist()}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


@dataclass(frozen=True)
class Rigid3d:
    """A rigid transform ``b_from_a``: ``x_b = rotation @ x_a + translation``."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "rotation", np.asarray(self.rotation, dtype=np.float64))
        object.__setattr__(self, "translation", np.asarray(self.translation, dtype=np.float64))
        if self.rotation.shape != (3, 3) or self.translation.shape != (3,):
            raise ValueError("Rigid3d needs a 3x3 rotation and a 3-vector translation")

    @classmethod
    def from_quat_wxyz(cls, q_wxyz, translation) -> Rigid3d:
        return cls(quat_wxyz_to_rotmat(q_wxyz), np.asarray(translation, dtype=np.float64))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, snap: bool = True) -> Rigid3d:
        """The transform ``[R | t]`` of a 3×4 or 4×4 matrix (a 4×4's last row is not read).

        With ``snap`` the rotation is first projected onto SO(3): the nearest rotation in the
        Frobenius norm, ``U · diag(1, 1, ±1) · Vᵀ`` from the SVD with the sign that makes the
        determinant +1. Text poses (7-Scenes' and ScanNet's ``pose.txt``) are orthonormal to
        only ~1e-4, and :meth:`inverse` takes Rᵀ for R⁻¹. ``snap=False`` keeps R as given, for
        poses already written from quaternions (MegaDepth's).
        """
        m = np.array(matrix, dtype=np.float64)  # a copy: the transform must not alias it
        if m.shape not in ((3, 4), (4, 4)):
            raise ValueError(f"a rigid transform needs a 3x4 or 4x4 matrix, got shape {m.shape}")
        rotation = m[:3, :3]
        if snap:
            u, _, vt = np.linalg.svd(rotation)
            rotation = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
        return cls(rotation, m[:3, 3])

    @classmethod
    def from_pycolmap(cls, rigid: pycolmap.Rigid3d) -> Rigid3d:
        return cls(rigid.rotation.matrix(), np.asarray(rigid.translation))

    def to_pycolmap(self) -> pycolmap.Rigid3d:
        x, y, z, w = (*self.quat_wxyz[1:], self.quat_wxyz[0])
        return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([x, y, z, w])), self.translation)

    @property
    def quat_wxyz(self) -> np.ndarray:
        return rotmat_to_quat_wxyz(self.rotation)

    def inverse(self) -> Rigid3d:
        """``a_from_b`` of this ``b_from_a``."""
        return Rigid3d(self.rotation.T, -self.rotation.T @ self.translation)

    def __mul__(self, other: Rigid3d) -> Rigid3d:
        """Composition: ``c_from_b * b_from_a = c_from_a``."""
        return Rigid3d(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def transform(self, points: np.ndarray) -> np.ndarray:
        """Map (..., 3) points from frame a into frame b."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    @property
    def origin_of_source(self) -> np.ndarray:
        """Origin of frame ``b`` expressed in frame ``a``; for cam_from_world, the camera centre."""
        return -self.rotation.T @ self.translation


def camera_center(cam_from_world: Rigid3d) -> np.ndarray:
    """Camera centre in world coordinates."""
    return cam_from_world.origin_of_source


def rotation_angle_deg(a_from_b: Rigid3d, c_from_b: Rigid3d) -> float:
    """Angle of the relative rotation between two rotations, in degrees."""
    cos = (np.trace(a_from_b.rotation.T @ c_from_b.rotation) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


# Larger is surely a typo (and pycolmap cannot even hold sizes beyond 64 bits).
_MAX_IMAGE_SIDE = 1_000_000


@functools.cache
def _model_params(model: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """Parameter names and focal-length indices of a COLMAP camera model, from pycolmap."""
    model_id = pycolmap.CameraModelId.__members__.get(model)
    if model_id is None or model_id == pycolmap.CameraModelId.INVALID:
        raise ValueError(f"unknown camera model {model!r}")
    camera = pycolmap.Camera.create_from_model_id(1, model_id, 1.0, 1, 1)
    names = tuple(n.strip() for n in camera.params_info.split(","))
    return names, tuple(camera.focal_length_idxs())


# Focal length in units of the image's longer side: beyond a 170° fisheye (~0.09) and a
# 2,000 mm lens on a full-frame sensor (~56); outside it a calibration is a typo.
FOCAL_PER_SIDE = (0.01, 100.0)

# Perspective models whose radial/tangential polynomial can fold the image over (their
# undistortion is iterative); fisheye models may legitimately see rays at 90° and beyond.
_POLYNOMIAL_DISTORTION = frozenset({"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"})


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera (model name, image size, parameters) as in hloc query lists."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        if not (0 < self.width <= _MAX_IMAGE_SIDE and 0 < self.height <= _MAX_IMAGE_SIDE):
            raise ValueError(
                f"invalid image size {self.width}x{self.height}: width and height must be "
                f"between 1 and {_MAX_IMAGE_SIDE:,} pixels"
            )
        names, focal_idxs = _model_params(self.model)
        if len(self.params) != len(names):
            raise ValueError(
                f"camera model {self.model} takes {len(names)} parameters "
                f"({', '.join(names)}), got {len(self.params)}"
            )
        for name, value in zip(names, self.params, strict=True):
            if not math.isfinite(value):
                raise ValueError(f"non-finite camera parameter {name} = {value}")
        # A zero focal length divides by zero later; a negative one flips the pose by 180°.
        for i in focal_idxs:
            if self.params[i] <= 0:
                raise ValueError(f"focal length {names[i]} must be > 0, got {self.params[i]:g}")
        side = max(self.width, self.height)
        for i in focal_idxs:
            if not FOCAL_PER_SIDE[0] <= self.params[i] / side <= FOCAL_PER_SIDE[1]:
                raise ValueError(
                    f"focal length {names[i]} = {self.params[i]:g} px is implausible for a "
                    f"{self.width}x{self.height} image (expected {FOCAL_PER_SIDE[0]:g} to "
                    f"{FOCAL_PER_SIDE[1]:g} times its longer side): check the calibration")
        for axis, size in (("cx", self.width), ("cy", self.height)):
            if axis in names and not 0 <= self.params[names.index(axis)] <= size:
                raise ValueError(f"principal point {axis} = {self.params[names.index(axis)]:g} "
                                 f"lies outside the {self.width}x{self.height} image")
        if self.model in _POLYNOMIAL_DISTORTION:
            self._check_invertible(names)

    def _check_invertible(self, names: tuple[str, ...]) -> None:
        """The distortion must map the image's border and centre back onto themselves through
        undistortion: parameters that do not (a radial k of 1e30) would give every keypoint a
        meaningless bearing, and a confident wrong pose."""
        w, h = self.width, self.height
        pts = np.array([[x, y] for x in (0.0, w / 2, w) for y in (0.0, h / 2, h)])
        camera = self.to_pycolmap()
        with np.errstate(all="ignore"):
            rays = np.asarray(camera.cam_from_img(pts), np.float64)
            back = np.asarray(camera.img_from_cam(np.c_[rays, np.ones(len(rays))]))
            error = float(np.max(np.abs(back - pts))) if back.shape == pts.shape else math.inf
        if not error <= 1.0:
            given = ", ".join(f"{n} = {v:g}" for n, v in zip(names, self.params, strict=True))
            raise ValueError(f"the {self.model} distortion ({given}) does not map the image's "
                             "corners back onto themselves: check the calibration")

    def to_tokens(self) -> list[str]:
        """``MODEL WIDTH HEIGHT p1 p2 …``, the query-list syntax (``repr`` floats round-trip
        exactly). The one writer of that line: query lists, ``map.h5``, sample caches."""
        return [self.model, str(self.width), str(self.height), *map(repr, self.params)]

    @classmethod
    def from_tokens(cls, tokens: list[str] | tuple[str, ...]) -> Camera:
        """The inverse of :meth:`to_tokens`; ``ValueError`` for a malformed camera."""
        if len(tokens) < 3:
            raise ValueError(f"expected 'MODEL WIDTH HEIGHT params...', got {' '.join(tokens)!r}")
        model, width, height, *params = tokens
        return cls(model, int(width), int(height), tuple(float(p) for p in params))

    @classmethod
    def from_pycolmap(cls, camera: pycolmap.Camera) -> Camera:
        return cls(camera.model.name, int(camera.width), int(camera.height), tuple(camera.params))

    def to_pycolmap(self) -> pycolmap.Camera:
        return pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=list(self.params)
        )

    @property
    def mean_focal(self) -> float:
        return float(self.to_pycolmap().mean_focal_length())

    def bearings(self, keypoints: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (x/z, y/z) of keypoints in hloc's pixel convention.

        hloc keypoints put (0, 0) at the centre of the top-left pixel; COLMAP puts it at the
        corner, hence the +0.5 before handing them to pycolmap.
        """
        if len(keypoints) == 0:
            return np.zeros((0, 2))
        pts = np.asarray(keypoints, dtype=np.float64) + 0.5
        return np.asarray(self.to_pycolmap().cam_from_img(pts), dtype=np.float64)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (hloc convention) of camera-frame points, distortion applied."""
        if len(points_cam) == 0:
            return np.zeros((0, 2))
        pix = np.asarray(self.to_pycolmap().img_from_cam(np.asarray(points_cam, np.float64)))
        return pix - 0.5
