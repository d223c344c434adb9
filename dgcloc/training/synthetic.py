"""Unlimited training samples from textured piecewise-planar scenes, rendered on the CPU.

Why: the real sets are small, and a matcher that sees only bearings and colours needs many
varied geometries. Every sample is a fresh random scene — a room (6 inward faces plus
furniture), a street canyon (two long façades and the ground), façades at several depths, or
boxes on a ground plane — each rectangle textured with a real photograph (mirror-tiled,
mip-mapped). Two views are ray cast with exact occlusion (nearest positive hit over all
rectangles, vectorised over pixels), lit differently (gain, gamma, white balance, vignetting,
per-plane shading), blurred and noised; the project's SIFT runs on both renders. The db
view's 3D points are its keypoints' rays cast into the scene (exact, no depth
interpolation), the query pose is the db pose perturbed by 5–30° and a translation, and GT
comes from reprojection (spec §1.6) restricted to points the query actually sees.
Everything draws from one generator seeded by (seed, index): same seed → identical sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import DgclocError
from ..features import ExtractConfig, extract_sift
from ..geometry import Camera, Rigid3d
from .render import UP, Photometry, PlanarScene, TextureBank, cast_rays, render
from .samples import (
    MatchingSample,
    bearings_in_frame,
    config_record,
    item_rng,
    maybe_control_outliers,
    pairs_from_bearings,
)
from .sfm_samples import TRAIN_EXTRACT

KINDS = ("room", "canyon", "facades", "boxes")


def look_at(center: np.ndarray, target: np.ndarray, roll: float = 0.0) -> Rigid3d | None:
    """cam_from_world looking from ``center`` at ``target`` (y down, up = +y), rolled;
    None when looking (almost) straight up or down."""
    z = target - center
    z = z / np.linalg.norm(z)
    if abs(z @ UP) > 0.97:
        return None
    y = -(UP - (UP @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    c, s = np.cos(roll), np.sin(roll)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.stack([x, y, z])
    return Rigid3d(rot, -rot @ center)


def random_rotation(rng: np.random.Generator, angle_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rvec = axis * np.radians(angle_deg)
    return cv2.Rodrigues(rvec)[0]


@dataclass(frozen=True)
class SyntheticConfig:
    """Scene, camera and image randomisation; defaults give 640×480 views with f ≈ 500."""

    kinds: tuple[str, ...] = KINDS
    width: int = 640
    height: int = 480
    focal: tuple[float, float] = (450.0, 600.0)
    rotation_deg: tuple[float, float] = (5.0, 30.0)
    translation: tuple[float, float] = (0.03, 0.3)  # × the db view's median depth
    min_gt: int = 30
    max_attempts: int = 30
    queries_per_scene: int = 3  # query poses tried before a new scene is drawn
    gain: tuple[float, float] = (0.7, 1.3)
    gamma: tuple[float, float] = (0.75, 1.35)
    white_balance: float = 0.12  # each channel × U(1 − wb, 1 + wb)
    vignetting: tuple[float, float] = (0.0, 0.35)
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    noise_sigma: tuple[float, float] = (0.5, 3.0)
    shade_jitter: float = 0.1
    occlusion_test: bool = True
    gt_threshold: float = 0.001
    outlier_rate: tuple[float, float] | None = None
    npts: tuple[int, int] = (100, 1024)
    extract: ExtractConfig = field(default_factory=lambda: TRAIN_EXTRACT)

    def __post_init__(self):
        unknown = set(self.kinds) - set(KINDS)
        if unknown or not self.kinds:
            raise DgclocError(f"unknown scene kinds {sorted(unknown)}; choose from {KINDS}")


class _SceneBuilder:
    """Accumulates textured rectangles for one scene."""

    def __init__(self, rng: np.random.Generator, bank: TextureBank):
        self.rng, self.n_textures, self.texture_side = rng, len(bank), bank.max_side
        self.rects: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = []
        self.solids: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.targets: list[int] = []

    def rect(self, origin, u, v, metres_per_texture: tuple[float, float], target: bool = True):
        if target:
            self.targets.append(len(self.rects))
        self.rects.append((np.asarray(origin, float), np.asarray(u, float), np.asarray(v, float),
                           self.rng.uniform(*metres_per_texture)))

    def cuboid(self, center, size, yaw: float, metres: tuple[float, float], bottom: bool = False,
               inward: bool = False, target: bool = True):
        """The faces of an upright box rotated by ``yaw`` about +y."""
        c, s = np.cos(yaw), np.sin(yaw)
        axes = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])  # rows: local x, y, z in world
        half = np.asarray(size, float) / 2
        center = np.asarray(center, float)
        for k in range(3):
            for sign in (-1, 1):
                if k == 1 and sign == -1 and not bottom:
                    continue
                i, j = [m for m in range(3) if m != k]
                face_c = center + sign * half[k] * axes[k]
                u, v = 2 * half[i] * axes[i], 2 * half[j] * axes[j]
                if (np.cross(u, v) @ axes[k] * sign < 0) != inward:
                    u, v = v, u
                self.rect(face_c - u / 2 - v / 2, u, v, metres, target)
        if not inward:
            self.solids.append((center, axes, half))

    def build(self, kind: str, lo, hi, sky: bool) -> PlanarScene:
        rng, n = self.rng, len(self.rects)
        origin, u, v, metres = (np.array(x) for x in zip(*self.rects, strict=True))
        texture = rng.integers(0, self.n_textures, n)
        texels = self.texture_side / metres  # one (max-size) texture width spans `metres`
        light = rng.normal(size=3)
        light[1] = abs(light[1]) + 0.5
        light /= np.linalg.norm(light)
        normal = np.cross(u, v)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        lambert = 0.45 + 0.55 * np.abs(normal @ light)
        tint = rng.uniform(0.85, 1.15, (n, 3))
        horizon = rng.uniform(150, 230, 3) if sky else np.zeros(3)
        zenith = horizon * rng.uniform(0.6, 0.9) if sky else np.zeros(3)
        return PlanarScene(
            kind=kind, origin=origin, u=u, v=v, texture=texture, texels_per_m=texels,
            tex_offset=rng.uniform(0, 2000, (n, 2)), shade=lambert[:, None] * tint,
            camera_lo=np.asarray(lo, float), camera_hi=np.asarray(hi, float),
            solids=self.solids, targets=np.array(self.targets), sky=np.stack([horizon, zenith]))


def build_scene(kind: str, rng: np.random.Generator, bank: TextureBank) -> PlanarScene:
    """A random scene of ``kind`` (see :data:`KINDS`)."""
    sb = _SceneBuilder(rng, bank)
    u = rng.uniform
    if kind == "room":
        sx, sy, sz = u(3, 10), u(2.4, 3.6), u(3, 10)
        sb.cuboid((sx / 2, sy / 2, sz / 2), (sx, sy, sz), 0.0, (1.0, 4.0), bottom=True,
                  inward=True)
        for _ in range(rng.integers(0, 4)):
            size = (u(0.4, 1.6), u(0.4, 2.0), u(0.4, 1.6))
            pos = (u(0.5, sx - 0.5), size[1] / 2, u(0.5, sz - 0.5))
            sb.cuboid(pos, size, u(0, np.pi), (0.5, 2.0))
        return sb.build(kind, (0.3, 0.8, 0.3), (sx - 0.3, min(2.2, sy - 0.3), sz - 0.3), False)
    if kind == "canyon":
        width, length = u(8, 20), u(40, 100)
        for x, normal_sign in ((0.0, 1), (width, -1)):
            height, z = u(6, 20), 0.0
            while z < length:
                seg = min(u(6, 15), length - z)
                uu, vv = np.array([0, 0, seg]), np.array([0, height, 0])
                if normal_sign < 0:
                    uu, vv = vv, uu
                sb.rect((x, 0, z), uu, vv, (3.0, 10.0))
                z += seg
        sb.rect((0, 0, 0), (0, 0, length), (width, 0, 0), (2.0, 6.0))
        return sb.build(kind, (1.5, 1.2, 0.15 * length), (width - 1.5, 5.0, 0.85 * length), True)
    if kind == "facades":
        nearest = np.inf
        for _ in range(rng.integers(3, 7)):
            z, width, height = u(4, 25), u(3, 12), u(3, 12)
            x0 = u(-10, 10) - width / 2
            sb.rect((x0, 0, z), (0, height, 0), (width, 0, 0), (2.0, 8.0))
            nearest = min(nearest, z)
        sb.rect((-40, 0, -20), (80, 0, 0), (0, 0, 70), (2.0, 6.0), target=False)
        return sb.build(kind, (-5, 1.0, -8), (5, 4.0, nearest - 1.5), True)
    if kind == "boxes":
        for _ in range(rng.integers(3, 8)):
            size = (u(0.5, 3), u(0.5, 3), u(0.5, 3))
            radius, angle = u(0, 4), u(0, 2 * np.pi)
            sb.cuboid((radius * np.cos(angle), size[1] / 2, radius * np.sin(angle)), size,
                      u(0, np.pi), (0.7, 3.0))
        sb.rect((-20, 0, -20), (0, 0, 40), (40, 0, 0), (1.5, 5.0), target=False)
        return sb.build(kind, (-12, 0.4, -12), (12, 5.0, 12), True)
    raise DgclocError(f"unknown scene kind {kind!r}; choose from {KINDS}")


class SyntheticSource:
    """Unlimited samples (no ``len``): ``sample(i, seed)`` depends only on (seed, i), the
    textures and the config."""

    def __init__(self, textures: TextureBank, config: SyntheticConfig | None = None):
        self.bank, self.config = textures, config or SyntheticConfig()

    def describe(self) -> dict:
        return {"kind": "synthetic", "config": config_record(self.config),
                "textures": [p.as_posix() for p in self.bank.paths],
                "texture_max_side": self.bank.max_side}

    def _camera(self, rng: np.random.Generator) -> Camera:
        c = self.config
        f = rng.uniform(*c.focal)
        return Camera("PINHOLE", c.width, c.height, (f, f, c.width / 2, c.height / 2))

    def _photometry(self, rng: np.random.Generator, n_planes: int) -> Photometry:
        c = self.config
        return Photometry(
            gain=rng.uniform(*c.gain), gamma=rng.uniform(*c.gamma),
            white_balance=tuple(rng.uniform(1 - c.white_balance, 1 + c.white_balance, 3)),
            vignetting=rng.uniform(*c.vignetting),
            blur_sigma=rng.uniform(*c.blur_sigma) if rng.random() < 0.6 else 0.0,
            noise_sigma=rng.uniform(*c.noise_sigma),
            shade_jitter=tuple(rng.uniform(1 - c.shade_jitter, 1 + c.shade_jitter, n_planes)))

    def _db_pose(self, scene: PlanarScene, rng: np.random.Generator) -> Rigid3d | None:
        for _ in range(20):
            center = rng.uniform(scene.camera_lo, scene.camera_hi)
            if not scene.camera_ok(center):
                continue
            p = rng.choice(scene.targets)
            target = scene.origin[p] + rng.uniform(0.15, 0.85) * scene.u[p] + rng.uniform(
                0.15, 0.85) * scene.v[p]
            if np.linalg.norm(target - center) < 1.0:
                continue
            pose = look_at(center, target, rng.normal(0, np.radians(5)))
            if pose is not None:
                return pose
        return None

    def sample(self, index: int, seed: int = 0) -> MatchingSample:
        """Sample ``index``; DgclocError if ``max_attempts`` draws give too few GT matches."""
        c = self.config
        rng = item_rng(seed, index, 0)  # the outlier control draws from item_rng(seed, index)
        attempts = 0
        while attempts < c.max_attempts:
            kind = c.kinds[rng.integers(len(c.kinds))]
            scene = build_scene(kind, rng, self.bank)
            db_pose = self._db_pose(scene, rng)
            if db_pose is None:
                attempts += 1
                continue
            db_cam = self._camera(rng)
            db_image, db_depth = render(scene, self.bank, db_cam, db_pose,
                                        self._photometry(rng, len(scene.origin)), rng)
            finite = np.isfinite(db_depth)
            if finite.mean() < 0.5:
                attempts += 1
                continue
            db_feat = extract_sift(db_image, c.extract)
            xyz, keep = self._back_project(scene, db_cam, db_pose, db_feat.keypoints)
            if len(keep) < c.min_gt:
                attempts += 1
                continue
            median_depth = float(np.median(db_depth[finite]))
            for _ in range(c.queries_per_scene):
                attempts += 1
                q_pose = self._query_pose(scene, db_pose, median_depth, rng)
                if q_pose is None:
                    continue
                q_cam = self._camera(rng)
                q_image, _ = render(scene, self.bank, q_cam, q_pose,
                                    self._photometry(rng, len(scene.origin)), rng)
                q_feat = extract_sift(q_image, c.extract)
                bearings2d = q_cam.bearings(q_feat.keypoints)
                projected, valid = bearings_in_frame(q_pose, xyz)
                if c.occlusion_test:
                    valid &= self._visible(scene, q_pose, xyz)
                gt = pairs_from_bearings(bearings2d, projected, valid, c.gt_threshold)
                if len(gt) < c.min_gt:
                    continue
                sample = MatchingSample(
                    name=f"synthetic:{seed}:{index}:{kind}",
                    keypoints2d=q_feat.keypoints, bearings2d=bearings2d, colors2d=q_feat.colors,
                    bearings3d=bearings_in_frame(db_pose, xyz)[0], colors3d=db_feat.colors[keep],
                    xyz3d=xyz, gt_pairs=gt, query_cam_from_world=q_pose,
                    db_cam_from_world=db_pose, query_camera=q_cam)
                controlled = maybe_control_outliers(sample, c.outlier_rate, c.npts, seed, index)
                if controlled is not None:
                    return controlled
        raise DgclocError(f"synthetic sample {index}: no view pair with {c.min_gt} GT matches in "
                          f"{c.max_attempts} attempts (do the textures have structure?)",
                          self.bank.paths[0].parent)

    def _back_project(self, scene: PlanarScene, camera: Camera, pose: Rigid3d,
                      keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points where the keypoints' rays hit the scene (float64), and which hit."""
        rays = np.c_[camera.bearings(keypoints), np.ones(len(keypoints))] @ pose.rotation
        t, plane, _, _ = cast_rays(scene, pose.origin_of_source, rays)
        keep = np.flatnonzero(plane >= 0)
        return pose.origin_of_source + t[keep, None] * rays[keep], keep

    def _visible(self, scene: PlanarScene, pose: Rigid3d, xyz: np.ndarray) -> np.ndarray:
        """Points not hidden behind another surface from the query centre."""
        center = pose.origin_of_source
        t, _, _, _ = cast_rays(scene, center, xyz - center)  # the point itself is at t = 1
        return t > 1 - 1e-6

    def _query_pose(self, scene: PlanarScene, db_pose: Rigid3d, median_depth: float,
                    rng: np.random.Generator) -> Rigid3d | None:
        c = self.config
        for _ in range(10):
            rot = random_rotation(rng, rng.uniform(*c.rotation_deg)) @ db_pose.rotation
            direction = rng.normal(size=3)
            offset = direction / np.linalg.norm(direction) * rng.uniform(
                *c.translation) * median_depth
            center = db_pose.origin_of_source + offset
            if scene.camera_ok(center):
                return Rigid3d(rot, -rot @ center)
        return None
