"""COLMAP models as flat arrays: read, filtered, rescaled and written without per-point objects.

The dataset adapters must filter, rescale and write COLMAP models with millions of 2D points
(7Scenes minus its test frames, Cambridge rescaled from 1024 px). pycolmap only offers
per-point objects, so models are handled here as numpy arrays (:class:`ModelArrays`), read
from and written to COLMAP's text format with vectorised parsing and formatting
(:mod:`.flat_text`); pycolmap converts the text to binary and checks it on the way.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from .flat_text import (
    csr_offsets,
    data_lines,
    format_numbers,
    join_records,
    join_rows,
    parse_flat_floats,
    parse_floats,
)

# Parameter indices of the focal lengths / principal point per COLMAP model: (fx, fy, cx, cy).
_INTRINSICS = {
    "SIMPLE_PINHOLE": (0, 0, 1, 2),
    "PINHOLE": (0, 1, 2, 3),
    "SIMPLE_RADIAL": (0, 0, 1, 2),
    "RADIAL": (0, 0, 1, 2),
    "OPENCV": (0, 1, 2, 3),
    "FULL_OPENCV": (0, 1, 2, 3),
}


def scale_camera(camera: Camera, width: int, height: int) -> Camera:
    """The camera for the same image resized to ``width`` × ``height`` (pixel corners fixed).

    Focal lengths and principal point scale with the image; distortion coefficients act on
    normalised coordinates and stay unchanged (hloc's ``scale_sfm_images``).
    """
    if camera.model not in _INTRINSICS:
        raise DgclocError(f"cannot rescale a {camera.model} camera")
    sx, sy = width / camera.width, height / camera.height
    params = list(camera.params)
    fx, fy, cx, cy = _INTRINSICS[camera.model]
    scale = np.ones(len(params))
    scale[[fx, cx]] = sx
    scale[[cy]] = sy
    if fy != fx:
        scale[fy] = sy
    return Camera(camera.model, int(width), int(height), tuple(np.asarray(params) * scale))


def principal_point(camera: Camera) -> tuple[float, float]:
    """(cx, cy) of a camera, in COLMAP's pixel convention."""
    if camera.model not in _INTRINSICS:
        raise DgclocError(f"no principal point known for a {camera.model} camera")
    _, _, cx, cy = _INTRINSICS[camera.model]
    return camera.params[cx], camera.params[cy]


@dataclass
class ModelArrays:
    """A COLMAP model (registered images only) as arrays.

    ``kp_*`` are every image's 2D points in COLMAP's pixel convention (origin at the corner of
    the top-left pixel), concatenated in image order with CSR offsets ``kp_offsets``;
    ``kp_point`` indexes ``point_*`` or is −1 for a 2D point without a 3D point.
    """

    cameras: dict[int, Camera]
    image_ids: np.ndarray  # (I,) int64
    image_names: list[str]
    image_camera_ids: np.ndarray  # (I,) int64
    qvec: np.ndarray  # (I, 4) wxyz of cam_from_world
    tvec: np.ndarray  # (I, 3)
    point_ids: np.ndarray  # (P,) int64
    xyz: np.ndarray  # (P, 3)
    rgb: np.ndarray  # (P, 3) uint8
    error: np.ndarray  # (P,)
    kp_offsets: np.ndarray  # (I+1,) int64
    kp_xy: np.ndarray  # (K, 2)
    kp_point: np.ndarray  # (K,) int64

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    def cam_from_world(self, index: int) -> Rigid3d:
        return Rigid3d.from_quat_wxyz(self.qvec[index], self.tvec[index])

    def camera(self, index: int) -> Camera:
        return self.cameras[int(self.image_camera_ids[index])]

    def poses(self) -> dict[str, Rigid3d]:
        return {n: self.cam_from_world(i) for i, n in enumerate(self.image_names)}

    def image_cameras(self) -> dict[str, Camera]:
        return {n: self.camera(i) for i, n in enumerate(self.image_names)}

    def reprojection_errors(self) -> np.ndarray:
        """(K,) pixel distance between each 2D point with a 3D point and that point's
        projection (NaN behind the camera); the model's own consistency check."""
        errors = np.full(len(self.kp_point), np.nan)
        for i in range(self.num_images):
            lo, hi = self.kp_offsets[i], self.kp_offsets[i + 1]
            sel = lo + np.flatnonzero(self.kp_point[lo:hi] >= 0)
            points_cam = self.cam_from_world(i).transform(self.xyz[self.kp_point[sel]])
            front = points_cam[:, 2] > 0
            proj = self.camera(i).project(points_cam[front]) + 0.5  # COLMAP convention
            errors[sel[front]] = np.linalg.norm(proj - self.kp_xy[sel[front]], axis=1)
        return errors[self.kp_point >= 0]

    def keypoint_image(self) -> np.ndarray:
        """(K,) image row of every 2D point."""
        return np.repeat(np.arange(self.num_images), np.diff(self.kp_offsets))

    def views_per_point(self) -> np.ndarray:
        """(P,) number of images observing each point."""
        has = self.kp_point >= 0
        pairs = np.unique(np.c_[self.kp_point[has], self.keypoint_image()[has]], axis=0)
        return np.bincount(pairs[:, 0].astype(np.int64), minlength=len(self.point_ids))

    def without_images(self, names: Iterable[str], min_views: int = 1) -> ModelArrays:
        """The model without ``names``: their 2D points go, and points left with fewer than
        ``min_views`` observing images (hloc's ``create_reference_sfm``: 1) are dropped."""
        drop = set(names)
        unknown = drop - set(self.image_names)
        if unknown:
            raise DgclocError(f"cannot remove {sorted(unknown)[:3]}: not images of the model")
        keep_img = np.array([n not in drop for n in self.image_names], dtype=bool)
        keep_kp = keep_img[self.keypoint_image()]
        kept = replace(
            self,
            image_ids=self.image_ids[keep_img],
            image_names=[n for n, k in zip(self.image_names, keep_img, strict=True) if k],
            image_camera_ids=self.image_camera_ids[keep_img],
            qvec=self.qvec[keep_img],
            tvec=self.tvec[keep_img],
            kp_offsets=csr_offsets(np.diff(self.kp_offsets)[keep_img]),
            kp_xy=self.kp_xy[keep_kp],
            kp_point=self.kp_point[keep_kp],
        )
        return kept.without_points(kept.views_per_point() < min_views)

    def without_points(self, drop: np.ndarray) -> ModelArrays:
        """Remove points where ``drop`` is True; their 2D points stay, without a 3D point."""
        keep = ~np.asarray(drop, dtype=bool)
        new_index = np.where(keep, np.cumsum(keep) - 1, -1)
        has = self.kp_point >= 0
        kp_point = np.full_like(self.kp_point, -1)
        kp_point[has] = new_index[self.kp_point[has]]
        return replace(self, point_ids=self.point_ids[keep], xyz=self.xyz[keep],
                       rgb=self.rgb[keep], error=self.error[keep], kp_point=kp_point)

    def rescaled(self, sizes: Mapping[int, tuple[int, int]]) -> ModelArrays:
        """Cameras (by id) resized to ``sizes[camera_id] = (width, height)``, 2D points too."""
        cameras = dict(self.cameras)
        factor = {}
        for cid, (w, h) in sizes.items():
            cam = self.cameras[cid]
            cameras[cid] = scale_camera(cam, w, h)
            factor[cid] = (w / cam.width, h / cam.height)
        per_image = np.array([factor.get(int(c), (1.0, 1.0)) for c in self.image_camera_ids])
        per_kp = per_image.reshape(-1, 2)[self.keypoint_image()]
        return replace(self, cameras=cameras, kp_xy=self.kp_xy * per_kp)

    # -- text I/O ---------------------------------------------------------------------------

    def to_text(self) -> dict[str, str]:
        """The three COLMAP text files (``cameras.txt``, ``images.txt``, ``points3D.txt``)."""
        cams = "".join(
            f"{cid} {c.model} {c.width} {c.height} {' '.join(map(repr, c.params))}\n"
            for cid, c in sorted(self.cameras.items())
        )
        counts = np.diff(self.kp_offsets)
        pid_of_kp = np.where(self.kp_point >= 0, self.point_ids[np.maximum(self.kp_point, 0)], -1)
        kp_text = join_rows(format_numbers(np.c_[self.kp_xy, pid_of_kp])) \
            if len(self.kp_xy) else np.zeros(0, str)
        image_lines = []
        for i, name in enumerate(self.image_names):
            if any(ch.isspace() for ch in name):
                raise DgclocError(f"image name {name!r} contains whitespace")
            head = " ".join([str(int(self.image_ids[i])),
                             *format_numbers(np.r_[self.qvec[i], self.tvec[i]]),
                             str(int(self.image_camera_ids[i])), name])
            lo, hi = self.kp_offsets[i], self.kp_offsets[i + 1]
            image_lines.append(head + "\n" + " ".join(kp_text[lo:hi].tolist()) + "\n")

        # points3D.txt: one header per point followed by its track, interleaved without a loop.
        point_lines = ""
        if len(self.point_ids):
            has = np.flatnonzero(self.kp_point >= 0)
            image_of_kp = np.repeat(self.image_ids, counts)
            idx2d = np.arange(len(self.kp_point)) - np.repeat(self.kp_offsets[:-1], counts)
            order = has[np.argsort(self.kp_point[has], kind="stable")]
            elems = np.char.add(np.char.add(" ", format_numbers(image_of_kp[order])),
                                np.char.add(" ", format_numbers(idx2d[order])))
            heads = join_rows(format_numbers(np.c_[self.point_ids, self.xyz, self.rgb,
                                                   self.error]))
            track_len = np.bincount(self.kp_point[has], minlength=len(self.point_ids))
            point_lines = join_records(heads, elems, track_len)[1:] + "\n"
        return {"cameras.txt": cams, "images.txt": "".join(image_lines),
                "points3D.txt": point_lines}

    def write(self, out_dir: Path) -> Path:
        """Write a binary COLMAP model (through pycolmap, which validates it); replaces
        ``out_dir``."""
        out_dir = Path(out_dir)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out_dir.parent, prefix=f".{out_dir.name}.") as tmp:
            text_dir, bin_dir = Path(tmp) / "text", Path(tmp) / "bin"
            text_dir.mkdir()
            bin_dir.mkdir()
            for name, text in self.to_text().items():
                (text_dir / name).write_text(text)
            try:
                rec = pycolmap.Reconstruction(text_dir)
            except Exception as err:  # pycolmap raises plain RuntimeError on bad models
                raise DgclocError(f"pycolmap rejected the model written here ({err})",
                                  out_dir) from None
            rec.write(bin_dir)
            if out_dir.exists():
                shutil.rmtree(out_dir)
            os.replace(bin_dir, out_dir)
        return out_dir

    @classmethod
    def read(cls, model_dir: Path, require_points: bool = False) -> ModelArrays:
        """Read a binary or text COLMAP model; a text model may lack ``points3D.txt``
        (Sattler's ``empty_all``)."""
        model_dir = Path(model_dir)
        if not model_dir.is_dir():
            raise DgclocError("COLMAP model folder not found", model_dir)
        if (model_dir / "images.txt").is_file():
            model = _read_text_model(model_dir)
        elif (model_dir / "images.bin").is_file():
            try:
                rec = pycolmap.Reconstruction(model_dir)
            except Exception as err:
                raise DgclocError(f"cannot read COLMAP model ({err})", model_dir) from None
            with tempfile.TemporaryDirectory() as tmp:
                rec.write_text(tmp)
                model = _read_text_model(Path(tmp), shown_as=model_dir)
        else:
            raise DgclocError("no COLMAP model here (expected images.bin or images.txt)",
                              model_dir)
        if require_points and len(model.point_ids) == 0:
            raise DgclocError("COLMAP model has no 3D points", model_dir)
        if model.num_images == 0:
            raise DgclocError("COLMAP model has no registered images", model_dir)
        return model


def _read_text_model(model_dir: Path, shown_as: Path | None = None) -> ModelArrays:
    shown = shown_as or model_dir
    cameras: dict[int, Camera] = {}
    cam_path = model_dir / "cameras.txt"
    if not cam_path.is_file():
        raise DgclocError("cameras.txt not found", shown)
    for number, line in data_lines(cam_path):
        tok = line.split()
        try:
            cameras[int(tok[0])] = Camera(tok[1], int(tok[2]), int(tok[3]),
                                          tuple(map(float, tok[4:])))
        except (ValueError, IndexError) as err:
            raise DgclocError(f"line {number}: bad camera ({err})", shown / "cameras.txt") \
                from None

    img_path = model_dir / "images.txt"
    lines = data_lines(img_path, keep_empty=True)
    heads: list[tuple[int, list[str]]] = []
    kp_rows: list[np.ndarray] = []
    i = 0
    while i < len(lines):
        number, line = lines[i]
        if not line:
            i += 1
            continue
        tok = line.split()
        if len(tok) < 10:
            raise DgclocError(f"line {number}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ "
                              "CAMERA_ID NAME'", shown / "images.txt")
        heads.append((number, tok))
        pts = lines[i + 1][1].split() if i + 1 < len(lines) else []
        values = parse_floats(pts, shown / "images.txt", number + 1)
        if len(values) % 3:
            raise DgclocError(f"line {number + 1}: 2D points must be (X, Y, POINT3D_ID) "
                              "triples", shown / "images.txt")
        kp_rows.append(values.reshape(-1, 3))
        i += 2
    for number, tok in heads:
        if int(tok[8]) not in cameras:
            raise DgclocError(f"line {number}: unknown camera id {tok[8]}", shown / "images.txt")
    head_values = np.array([parse_floats(t[1:8], shown / "images.txt", n) for n, t in heads]
                           ).reshape(-1, 7)
    kps = np.concatenate(kp_rows) if kp_rows else np.zeros((0, 3))

    pts_path = model_dir / "points3D.txt"
    point_rows = [(n, line.split(None, 8)[:8]) for n, line in data_lines(pts_path)] \
        if pts_path.is_file() else []
    if any(len(t) < 8 for _, t in point_rows):
        bad = next(n for n, t in point_rows if len(t) < 8)
        raise DgclocError(f"line {bad}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK[]'",
                          shown / "points3D.txt")
    pts = parse_flat_floats(point_rows, shown / "points3D.txt").reshape(-1, 8)
    order = np.argsort(pts[:, 0], kind="stable")
    pts = pts[order]
    point_ids = pts[:, 0].astype(np.int64)
    kp_pid = kps[:, 2].astype(np.int64)
    kp_point = np.full(len(kps), -1, np.int64)
    has = kp_pid >= 0
    idx = np.searchsorted(point_ids, kp_pid[has])
    idx = np.clip(idx, 0, max(len(point_ids) - 1, 0))
    if len(point_ids) and has.any():
        if not np.all(point_ids[idx] == kp_pid[has]):
            raise DgclocError("images.txt refers to 3D points missing from points3D.txt", shown)
        kp_point[has] = idx
    elif has.any() and pts_path.is_file():
        raise DgclocError("images.txt refers to 3D points missing from points3D.txt", shown)
    return ModelArrays(
        cameras=cameras,
        image_ids=np.array([int(t[0]) for _, t in heads], dtype=np.int64),
        image_names=[" ".join(t[9:]) for _, t in heads],
        image_camera_ids=np.array([int(t[8]) for _, t in heads], dtype=np.int64),
        qvec=head_values[:, :4],
        tvec=head_values[:, 4:7],
        point_ids=point_ids,
        xyz=pts[:, 1:4],
        rgb=np.clip(pts[:, 4:7], 0, 255).astype(np.uint8),
        error=pts[:, 7],
        kp_offsets=csr_offsets(np.array([len(r) for r in kp_rows], dtype=np.int64)),
        kp_xy=kps[:, :2],
        kp_point=kp_point,
    )


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header, without decoding the pixels."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("image not found", path)
    try:
        from PIL import Image  # a dependency of matplotlib
    except ImportError:  # pragma: no cover - Pillow ships with matplotlib
        import cv2

        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DgclocError("cannot read image", path) from None
        return int(image.shape[1]), int(image.shape[0])
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except OSError as err:
        raise DgclocError(f"cannot read image header ({err})", path) from None
