"""The synthetic scenes' CPU renderer: textured rectangles, ray cast with exact occlusion
(vectorised over pixels), mip-mapped texture lookups and a photometric model (gain, gamma,
white balance, vignetting, per-plane shading), so two views of one scene differ as photos do."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DgclocError
from ..features import IMAGE_EXTENSIONS, read_image_rgb
from ..geometry import Camera, Rigid3d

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
