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
from pathlib import Path

import cv2
import numpy as np

from ..errors import DgclocError
from ..features import IMAGE_EXTENSIONS, ExtractConfig, extract_sift, read_image_rgb
from ..geometry import Camera, Rigid3d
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
UP = np.array([0.0, 1.0, 0.0])  # world up; the ground is y = 0


class TextureBank:
    """Photographs as mip-mapped uint8 textures, loaded on first use and kept."""

    def __init__(self, paths: list[Path], max_side: int = 640, levels: int = 6):
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise DgclocError("no texture images given")
        self.max_side, self.levels = max_side, levels
        self._pyramids: dict[int, list[np.ndarray]] = {}

    @classmethod
    def from_folders(cls, folders: list[Path] | Path, **kwargs) -> TextureBank:
        """Every image under the folders (recursively), in sorted order."""
        folders = [folders] if isinstance(folders, str | Path) else list(folders)
        paths = []
        for folder in map(Path, folders):
            if not folder.is_dir():
                raise DgclocError("texture folder not found", folder)
            paths += sorted(p for p in folder.rglob("*")
                            if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not paths:
            raise DgclocError("no images found for textures", folders[0] if folders else None)
        return cls(paths, **kwargs)

    def __len__(self) -> int:
        return len(self.paths)

    def pyramid(self, i: int) -> list[np.ndarray]:
        """Level 0 resized so both sides are multiples of 2^levels: exact halving below."""
        if i not in self._pyramids:
            image = read_image_rgb(self.paths[i])
            h, w = image.shape[:2]
            scale = min(1.0, self.max_side / max(h, w))
            step = 2 ** (self.levels - 1)
            size = (max(step, round(w * scale / step) * step),
                    max(step, round(h * scale / step) * step))
            pyr = [cv2.resize(image, size, interpolation=cv2.INTER_AREA)]
            for _ in range(self.levels - 1):
                pyr.append(cv2.pyrDown(pyr[-1]))
            self._pyramids[i] = pyr
        return self._pyramids[i]


@dataclass
class PlanarScene:
    """Rectangles ``origin + a·u + b·v`` (a, b ∈ [0, 1], u ⟂ v) with their textures, and
    where cameras may go (a box minus solid cuboids)."""

    kind: str
    origin: np.ndarray  # (P, 3)
    u: np.ndarray  # (P, 3)
    v: np.ndarray  # (P, 3)
    texture: np.ndarray  # (P,) index into the bank
    texels_per_m: np.ndarray  # (P,)
    tex_offset: np.ndarray  # (P, 2) texels
    shade: np.ndarray  # (P, 3) per-plane lighting × tint
    camera_lo: np.ndarray  # (3,)
    camera_hi: np.ndarray  # (3,)
    solids: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # (centre, axes rows, half size)
    targets: np.ndarray  # (T,) planes the db camera may look at
    sky: np.ndarray  # (2, 3) horizon and zenith colour

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def camera_ok(self, center: np.ndarray, margin: float = 0.25) -> bool:
        if (center < self.camera_lo).any() or (center > self.camera_hi).any():
            return False
        for c, axes, half in self.solids:
            if (np.abs(axes @ (center - c)) < half + margin).all():
                return False
        return True


def cast_rays(
    scene: PlanarScene, center: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest positive hit of rays ``center + t·dirs`` over all rectangles.

    Returns (t, plane, a, b): t = inf and plane = -1 where nothing is hit. Loops over
    planes (tens), vectorised over rays; the dtype follows ``dirs``.
    """
    dtype = dirs.dtype
    n_rays = len(dirs)
    best_t = np.full(n_rays, np.inf, dtype)
    best_p = np.full(n_rays, -1, np.int64)
    best_a = np.zeros(n_rays, dtype)
    best_b = np.zeros(n_rays, dtype)
    normals = np.cross(scene.u, scene.v)
    rel = center[None] - scene.origin  # (P, 3)
    eps = 1e-6
    for p in range(len(scene.origin)):
        n, u, v = normals[p].astype(dtype), scene.u[p].astype(dtype), scene.v[p].astype(dtype)
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = dtype.type(-(rel[p] @ normals[p])) / denom
        cand = np.flatnonzero((t > eps) & (t < best_t))
        if not len(cand):
            continue
        tc, dc = t[cand], dirs[cand]
        a = (dtype.type(rel[p] @ scene.u[p]) + tc * (dc @ u)) / dtype.type(u @ u)
        b = (dtype.type(rel[p] @ scene.v[p]) + tc * (dc @ v)) / dtype.type(v @ v)
        inside = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        sel = cand[inside]
        best_t[sel], best_p[sel], best_a[sel], best_b[sel] = tc[inside], p, a[inside], b[inside]
    return best_t, best_p, best_a, best_b


def _bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(n, 3) float32 bilinear lookup with mirrored repeat; x, y in texel units (0 = centre
    of texel 0). OpenCV's remap does the work (maps must be 2-D and < 32767 rows)."""
    h, w = tex.shape[:2]
    n, cols = len(x), 4096
    size = -(-n // cols) * cols
    maps = []
    for coord, period in ((x, 2 * w), (y, 2 * h)):
        m = np.zeros(size, np.float32)
        m[:n] = np.mod(coord + 0.5, period) - 0.5  # one mirrored period; REFLECT does the rest
        maps.append(m.reshape(-1, cols))
    out = cv2.remap(tex, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1, 3)[:n].astype(np.float32)


def _trilinear(pyr: list[np.ndarray], x: np.ndarray, y: np.ndarray, level: np.ndarray):
    """Mip-mapped lookup: blend of the two pyramid levels around ``level``."""
    level = np.clip(level, 0, len(pyr) - 1)
    lo = np.floor(level).astype(np.int64)
    w = (level - lo)[:, None].astype(np.float32)
    out = np.zeros((len(x), 3), np.float32)
    for k in np.flatnonzero(np.bincount(lo)):
        sel = np.flatnonzero(lo == k)
        s = 2.0 ** -k
        c0 = _bilinear(pyr[k], (x[sel] + 0.5) * s - 0.5, (y[sel] + 0.5) * s - 0.5)
        if k + 1 < len(pyr):
            s1 = s / 2
            c1 = _bilinear(pyr[k + 1], (x[sel] + 0.5) * s1 - 0.5, (y[sel] + 0.5) * s1 - 0.5)
            out[sel] = c0 * (1 - w[sel]) + c1 * w[sel]
        else:
            out[sel] = c0
    return out


@dataclass(frozen=True)
class Photometry:
    """How one view differs in exposure and optics."""

    gain: float = 1.0
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignetting: float = 0.0
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0  # in 0–255 units
    shade_jitter: tuple[float, ...] = ()  # per-plane lighting factor of this view


def _grid(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Normalised x (W,) and y (H,) of the pixel centres (hloc convention)."""
    fx, fy, cx, cy = camera.params
    xs = (np.arange(camera.width) + 0.5 - cx) / fx
    ys = (np.arange(camera.height) + 0.5 - cy) / fy
    return xs.astype(np.float32), ys.astype(np.float32)


def _screen_box(camera: Camera, corners_cam: np.ndarray) -> tuple[int, int, int, int] | None:
    """Pixel bounding box (x0, x1, y0, y1) of a rectangle clipped to z > near; None if the
    rectangle is behind the camera or off-screen."""
    near = 1e-3
    poly = []
    for i in range(4):  # Sutherland–Hodgman against the near plane
        p, q = corners_cam[i], corners_cam[(i + 1) % 4]
        if p[2] > near:
            poly.append(p)
        if (p[2] > near) != (q[2] > near):
            poly.append(p + (q - p) * (near - p[2]) / (q[2] - p[2]))
    if not poly:
        return None
    poly = np.array(poly)
    fx, fy, cx, cy = camera.params
    px = fx * poly[:, 0] / poly[:, 2] + cx - 0.5
    py = fy * poly[:, 1] / poly[:, 2] + cy - 0.5
    x0, x1 = max(int(np.floor(px.min())) - 1, 0), min(int(np.ceil(px.max())) + 2, camera.width)
    y0, y1 = max(int(np.floor(py.min())) - 1, 0), min(int(np.ceil(py.max())) + 2, camera.height)
    return (x0, x1, y0, y1) if x0 < x1 and y0 < y1 else None


def cast_pixels(
    scene: PlanarScene, camera: Camera, cam_from_world: Rigid3d
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cast_rays` for every pixel centre of a PINHOLE view, as (H, W) arrays.

    Each rectangle is only tested inside its screen bounding box, and the ray·vector
    products are separable in the pixel grid (x·n_x + y·n_y + n_z in the camera frame), so
    the cost is about the rectangles' screen area, not pixels × rectangles.
    """
    h, w = camera.height, camera.width
    xs, ys = _grid(camera)
    rot = cam_from_world.rotation
    center = cam_from_world.origin_of_source
    best_t = np.full((h, w), np.inf, np.float32)
    best_p = np.full((h, w), -1, np.int64)
    best_a = np.zeros((h, w), np.float32)
    best_b = np.zeros((h, w), np.float32)
    normals = np.cross(scene.u, scene.v)
    for p in range(len(scene.origin)):
        o, u, v = scene.origin[p], scene.u[p], scene.v[p]
        corners = cam_from_world.transform(np.array([o, o + u, o + u + v, o + v]))
        box = _screen_box(camera, corners)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        bx, by = xs[x0:x1][None], ys[y0:y1][:, None]

        def dot(vec, bx=bx, by=by):  # (world dir of each pixel) · vec, z_cam = 1
            c = (rot @ vec).astype(np.float32)
            return bx * c[0] + by * c[1] + c[2]

        rel = center - o
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(-(rel @ normals[p])) / dot(normals[p])
        a = (np.float32(rel @ u) + t * dot(u)) / np.float32(u @ u)
        b = (np.float32(rel @ v) + t * dot(v)) / np.float32(v @ v)
        blk = best_t[y0:y1, x0:x1]
        hit = (t > 1e-6) & (t < blk) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        blk[hit] = t[hit]
        best_p[y0:y1, x0:x1][hit] = p
        best_a[y0:y1, x0:x1][hit] = a[hit]
        best_b[y0:y1, x0:x1][hit] = b[hit]
    return best_t, best_p, best_a, best_b


def render(
    scene: PlanarScene,
    bank: TextureBank,
    camera: Camera,
    cam_from_world: Rigid3d,
    photometry: Photometry,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 image, z-depth float32 with inf for sky) of a PINHOLE view."""
    h, w = camera.height, camera.width
    t, plane, a, b = (x.ravel() for x in cast_pixels(scene, camera, cam_from_world))
    xs, ys = _grid(camera)
    x_n, y_n = np.tile(xs, h), np.repeat(ys, w)
    ray_norm = np.sqrt(x_n**2 + y_n**2 + 1)
    rot = cam_from_world.rotation
    up_c = (rot @ UP).astype(np.float32)
    elevation = np.clip((x_n * up_c[0] + y_n * up_c[1] + up_c[2]) / ray_norm, 0, 1)[:, None]
    color = (scene.sky[0] * (1 - elevation) + scene.sky[1] * elevation).astype(np.float32)
    normals_c = (scene.normal @ rot.T).astype(np.float32)
    focal = float(np.sqrt(camera.params[0] * camera.params[1]))
    order = np.argsort(plane, kind="stable")
    bounds = np.searchsorted(plane[order], np.arange(len(scene.origin) + 1))
    for p in range(len(scene.origin)):
        sel = order[bounds[p]:bounds[p + 1]]
        if not len(sel):
            continue
        scale = scene.texels_per_m[p]
        x = a[sel] * (np.linalg.norm(scene.u[p]) * scale) + scene.tex_offset[p, 0]
        y = b[sel] * (np.linalg.norm(scene.v[p]) * scale) + scene.tex_offset[p, 1]
        n = normals_c[p]
        cos = np.maximum(np.abs(x_n[sel] * n[0] + y_n[sel] * n[1] + n[2]) / ray_norm[sel], 0.05)
        footprint = t[sel] * ray_norm[sel] / focal * scale / np.sqrt(cos)
        level = np.log2(np.maximum(footprint, 1.0))
        shade = scene.shade[p] * (photometry.shade_jitter[p] if photometry.shade_jitter else 1)
        color[sel] = _trilinear(bank.pyramid(int(scene.texture[p])), x, y, level) * shade.astype(
            np.float32)
    image = color.reshape(h, w, 3) * np.float32(1 / 255)
    image *= np.asarray(photometry.white_balance, np.float32) * np.float32(photometry.gain)
    if photometry.vignetting:
        r2 = ((x_n**2 + y_n**2) * (focal / max(w, h)) ** 2).reshape(h, w, 1)
        image *= 1 - np.float32(photometry.vignetting) * r2 / r2.max()
    image = cv2.pow(np.clip(image, 0, 1), photometry.gamma) * np.float32(255)
    if photometry.blur_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), photometry.blur_sigma)
    if photometry.noise_sigma > 0:
        noise = rng.standard_normal(image.shape, dtype=np.float32)
        image += noise * np.float32(photometry.noise_sigma)
    return np.clip(image + 0.5, 0, 255).astype(np.uint8), t.reshape(h, w)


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
