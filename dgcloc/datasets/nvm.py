"""COLMAP models as flat arrays, and the VisualSFM NVM_V3 importer built on them.

The dataset adapters must filter, rescale and write COLMAP models with millions of 2D points
(7Scenes minus its test frames, Cambridge rescaled from 1024 px). pycolmap only offers
per-point objects, so models are handled here as numpy arrays (:class:`ModelArrays`), read
from and written to COLMAP's text format with vectorised parsing and formatting; pycolmap
converts the text to binary and checks it on the way.

NVM (``reconstruction.nvm`` of Cambridge Landmarks, Aachen's ``aachen_cvpr2018_db.nvm``)
follows VisualSFM and the conventions of COLMAP's ``Reconstruction::ExportNVM``:

* camera line ``name f qw qx qy qz cx cy cz r 0``: quaternion of the world→camera rotation,
  camera **centre** c (so t = −R c), radial distortion r;
* point line ``x y z r g b n (image feature x y)×n``, 2D measurements relative to the
  principal point, taken as the image centre (w/2, h/2) in COLMAP's pixel convention;
* VisualSFM undistorts measurements (x_u = x_d (1 + r |x_d|²), normalised coordinates)
  while COLMAP distorts projections, so SIMPLE_RADIAL k = −r, the first-order inverse
  that ExportNVM also writes. A COLMAP → NVM → COLMAP round trip is exact.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from itertools import chain
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d, quat_wxyz_to_rotmat
from ..io.atomic import write_text_atomic

# Parameter indices of the focal lengths / principal point per COLMAP model: (fx, fy, cx, cy).
_INTRINSICS = {
    "SIMPLE_PINHOLE": (0, 0, 1, 2),
    "PINHOLE": (0, 1, 2, 3),
    "SIMPLE_RADIAL": (0, 0, 1, 2),
    "RADIAL": (0, 0, 1, 2),
    "OPENCV": (0, 1, 2, 3),
    "FULL_OPENCV": (0, 1, 2, 3),
}


def _csr(lengths: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def _fmt(values: np.ndarray) -> np.ndarray:
    """Shortest round-trip text of each number (integers print without a decimal point)."""
    return np.char.mod("%.17g", np.asarray(values, dtype=np.float64))


def _join_rows(table: np.ndarray) -> np.ndarray:
    """One space-joined string per row of a 2D string array."""
    out = table[:, 0]
    for col in range(1, table.shape[1]):
        out = np.char.add(np.char.add(out, " "), table[:, col])
    return out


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
            kp_offsets=_csr(np.diff(self.kp_offsets)[keep_img]),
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
        kp_text = _join_rows(np.c_[_fmt(self.kp_xy[:, 0]), _fmt(self.kp_xy[:, 1]),
                                   _fmt(pid_of_kp)]) if len(self.kp_xy) else np.zeros(0, str)
        image_lines = []
        for i, name in enumerate(self.image_names):
            if any(ch.isspace() for ch in name):
                raise DgclocError(f"image name {name!r} contains whitespace")
            head = " ".join([str(int(self.image_ids[i])), *_fmt(self.qvec[i]),
                             *_fmt(self.tvec[i]), str(int(self.image_camera_ids[i])), name])
            lo, hi = self.kp_offsets[i], self.kp_offsets[i + 1]
            image_lines.append(head + "\n" + " ".join(kp_text[lo:hi].tolist()) + "\n")

        # points3D.txt: one header per point followed by its track, interleaved without a loop.
        point_lines = ""
        if len(self.point_ids):
            has = np.flatnonzero(self.kp_point >= 0)
            image_of_kp = np.repeat(self.image_ids, counts)
            idx2d = np.arange(len(self.kp_point)) - np.repeat(self.kp_offsets[:-1], counts)
            order = has[np.argsort(self.kp_point[has], kind="stable")]
            elems = np.char.add(np.char.add(" ", _fmt(image_of_kp[order])),
                                np.char.add(" ", _fmt(idx2d[order])))
            heads = _join_rows(np.c_[_fmt(self.point_ids), _fmt(self.xyz[:, 0]),
                                     _fmt(self.xyz[:, 1]), _fmt(self.xyz[:, 2]),
                                     _fmt(self.rgb[:, 0]), _fmt(self.rgb[:, 1]),
                                     _fmt(self.rgb[:, 2]), _fmt(self.error)])
            track_len = np.bincount(self.kp_point[has], minlength=len(self.point_ids))
            head_pos = _csr(track_len)[:-1] + np.arange(len(self.point_ids))
            tokens = np.empty(len(heads) + len(elems), dtype=object)
            is_head = np.zeros(len(tokens), bool)
            is_head[head_pos] = True
            tokens[head_pos] = np.char.add("\n", heads)
            tokens[~is_head] = elems
            point_lines = "".join(tokens.tolist())[1:] + "\n"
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


def _data_lines(path: Path, keep_empty: bool = False) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DgclocError(f"cannot read: {err}", path) from None
    return [(n, s.strip()) for n, s in enumerate(text.splitlines(), start=1)
            if not s.lstrip().startswith("#") and (keep_empty or s.strip())]


def _floats(tokens: list[str], path: Path, line: int) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        raise DgclocError(f"line {line}: expected numbers, got {' '.join(tokens)[:80]!r}",
                          path) from None


def _flat_floats(rows: list[tuple[int, list[str]]], path: Path) -> np.ndarray:
    """All tokens of many lines as one float array; an error names the first bad line."""
    try:
        return np.array(list(chain.from_iterable(t for _, t in rows)), dtype=np.float64)
    except ValueError:
        for number, tokens in rows:
            _floats(tokens, path, number)
        raise


def _read_text_model(model_dir: Path, shown_as: Path | None = None) -> ModelArrays:
    shown = shown_as or model_dir
    cameras: dict[int, Camera] = {}
    cam_path = model_dir / "cameras.txt"
    if not cam_path.is_file():
        raise DgclocError("cameras.txt not found", shown)
    for number, line in _data_lines(cam_path):
        tok = line.split()
        try:
            cameras[int(tok[0])] = Camera(tok[1], int(tok[2]), int(tok[3]),
                                          tuple(map(float, tok[4:])))
        except (ValueError, IndexError) as err:
            raise DgclocError(f"line {number}: bad camera ({err})", shown / "cameras.txt") \
                from None

    img_path = model_dir / "images.txt"
    lines = _data_lines(img_path, keep_empty=True)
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
        values = _floats(pts, shown / "images.txt", number + 1)
        if len(values) % 3:
            raise DgclocError(f"line {number + 1}: 2D points must be (X, Y, POINT3D_ID) "
                              "triples", shown / "images.txt")
        kp_rows.append(values.reshape(-1, 3))
        i += 2
    for number, tok in heads:
        if int(tok[8]) not in cameras:
            raise DgclocError(f"line {number}: unknown camera id {tok[8]}", shown / "images.txt")
    head_values = np.array([_floats(t[1:8], shown / "images.txt", n) for n, t in heads]
                           ).reshape(-1, 7)
    kps = np.concatenate(kp_rows) if kp_rows else np.zeros((0, 3))

    pts_path = model_dir / "points3D.txt"
    point_rows = [(n, line.split(None, 8)[:8]) for n, line in _data_lines(pts_path)] \
        if pts_path.is_file() else []
    if any(len(t) < 8 for _, t in point_rows):
        bad = next(n for n, t in point_rows if len(t) < 8)
        raise DgclocError(f"line {bad}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK[]'",
                          shown / "points3D.txt")
    pts = _flat_floats(point_rows, shown / "points3D.txt").reshape(-1, 8)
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
        kp_offsets=_csr(np.array([len(r) for r in kp_rows], dtype=np.int64)),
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


# -- NVM ------------------------------------------------------------------------------------


@dataclass
class NVMModel:
    """One model of an NVM_V3 file, as stored (VisualSFM conventions)."""

    names: list[str]
    focal: np.ndarray  # (C,)
    q_wxyz: np.ndarray  # (C, 4) world→camera rotation
    centers: np.ndarray  # (C, 3) camera centres in world coordinates
    radial: np.ndarray  # (C,) VisualSFM radial distortion r
    xyz: np.ndarray  # (P, 3)
    rgb: np.ndarray  # (P, 3) uint8
    obs_point: np.ndarray  # (O,) int64
    obs_image: np.ndarray  # (O,) int64
    obs_feature: np.ndarray  # (O,) int64
    obs_xy: np.ndarray  # (O, 2) pixels relative to the principal point (image centre)

    def cam_from_world(self, index: int) -> Rigid3d:
        rotation = quat_wxyz_to_rotmat(self.q_wxyz[index])
        return Rigid3d(rotation, -rotation @ self.centers[index])


def _parse_points(rows: list[tuple[int, str]], n_cams: int, path: Path) -> tuple:
    """Point lines → arrays, with every line's token count validated (no per-point loop
    beyond splitting the text)."""
    split = [(n, line.split()) for n, line in rows]
    ntok = np.array([len(s) for _, s in split], dtype=np.int64)
    numbers = np.array([n for n, _ in rows])
    short = np.flatnonzero(ntok < 7)
    if len(short):
        raise DgclocError(f"line {numbers[short[0]]}: expected 'x y z r g b n measurements'",
                          path)
    flat = _flat_floats(split, path)
    starts = _csr(ntok)[:-1]
    n_meas = flat[starts + 6]
    bad = np.flatnonzero((n_meas != np.round(n_meas)) | (ntok != 7 + 4 * n_meas))
    if len(bad):
        raise DgclocError(f"line {numbers[bad[0]]}: {int(ntok[bad[0]])} values do not match "
                          f"its {flat[starts[bad[0]] + 6]:g} measurements", path)
    n_meas = n_meas.astype(np.int64)
    xyz = flat[starts[:, None] + np.arange(3)]
    rgb = flat[starts[:, None] + np.arange(3, 6)]
    first = np.repeat(starts + 7, n_meas)
    within = np.arange(int(n_meas.sum())) - np.repeat(_csr(n_meas)[:-1], n_meas)
    m = first + 4 * within
    obs_image = flat[m].astype(np.int64)
    wrong = np.flatnonzero((obs_image < 0) | (obs_image >= n_cams))
    if len(wrong):
        line = numbers[np.repeat(np.arange(len(rows)), n_meas)[wrong[0]]]
        raise DgclocError(f"line {line}: measurement in image {obs_image[wrong[0]]}, but the "
                          f"model has {n_cams} cameras", path)
    return (xyz, np.clip(rgb, 0, 255).astype(np.uint8),
            np.repeat(np.arange(len(rows)), n_meas), obs_image,
            flat[m + 1].astype(np.int64), np.c_[flat[m + 2], flat[m + 3]])


def read_nvm(path: Path) -> list[NVMModel]:
    """All models of an NVM_V3 file (VisualSFM may write several, then a 0)."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("NVM file not found", path)
    rows = _data_lines(path)
    if not rows or not rows[0][1].startswith("NVM_V3"):
        raise DgclocError("not an NVM_V3 file (first line must be NVM_V3)", path)
    header = rows[0][1].split()
    if header[0] != "NVM_V3" or len(header) > 1:
        raise DgclocError(f"unsupported NVM variant {rows[0][1]!r} (only plain NVM_V3: "
                          "per-camera focal, quaternion and centre)", path)
    models, i = [], 1

    def count(at: int) -> int:
        number, line = rows[at]
        tok = line.split()
        if len(tok) != 1 or not tok[0].isdigit():
            raise DgclocError(f"line {number}: expected a count, got {line[:60]!r}", path)
        return int(tok[0])

    while i < len(rows):
        n_cams = count(i)
        if n_cams == 0:
            break
        cam_rows = rows[i + 1:i + 1 + n_cams]
        if len(cam_rows) < n_cams:
            raise DgclocError(f"file ends inside the camera list of model {len(models) + 1}",
                              path)
        names, values = [], []
        for number, line in cam_rows:
            tok = line.split()
            if len(tok) not in (10, 11):
                raise DgclocError(f"line {number}: expected 'name f qw qx qy qz cx cy cz r 0'",
                                  path)
            names.append(tok[0])
            values.append(_floats(tok[1:10], path, number))
        cams = np.array(values)
        i += 1 + n_cams
        if i >= len(rows):
            raise DgclocError(f"file ends before the point count of model {len(models) + 1}",
                              path)
        n_pts = count(i)
        pt_rows = rows[i + 1:i + 1 + n_pts]
        if len(pt_rows) < n_pts:
            raise DgclocError(f"file ends inside the point list of model {len(models) + 1} "
                              f"({len(pt_rows)} of {n_pts} points)", path)
        if n_pts:
            xyz, rgb, obs_point, obs_image, obs_feature, obs_xy = _parse_points(
                pt_rows, n_cams, path)
        else:
            xyz, rgb = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
            obs_point = obs_image = obs_feature = np.zeros(0, np.int64)
            obs_xy = np.zeros((0, 2))
        i += 1 + n_pts
        models.append(NVMModel(names, cams[:, 0], cams[:, 1:5], cams[:, 5:8], cams[:, 8],
                               xyz, rgb, obs_point, obs_image, obs_feature, obs_xy))
        if i < len(rows) and not rows[i][1].split()[0].isdigit():
            break  # trailing PLY section or comments
    if not models:
        raise DgclocError("NVM file holds no model", path)
    return models


def _resolve_name(image_dir: Path, name: str) -> str:
    """The on-disk name of an NVM image: as written, or the same stem with another
    image extension (Cambridge's NVM and the released images differ in extension)."""
    if (image_dir / name).is_file():
        return name
    stem = Path(name).with_suffix("")
    for ext in (".png", ".jpg", ".jpeg", ".JPG", ".PNG"):
        if (image_dir / stem.with_suffix(ext)).is_file():
            return stem.with_suffix(ext).as_posix()
    raise DgclocError(f"image {name!r} of the NVM model not found (give image_sizes "
                      "instead)", image_dir)


def nvm_to_model(
    nvm: NVMModel,
    image_dir: Path | None = None,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
) -> ModelArrays:
    """COLMAP arrays of an NVM model: one SIMPLE_RADIAL camera per image (f, w/2, h/2, −r).

    Image sizes come from ``image_sizes`` (NVM name → (w, h)) or from the image headers in
    ``image_dir``; NVM does not store them. With ``image_dir`` the names are the on-disk
    names (extension fixed where only the extension differs).
    """
    names, sizes = [], []
    for name in nvm.names:
        if image_sizes is not None and name in image_sizes:
            names.append(name)
            sizes.append(tuple(image_sizes[name]))
        elif image_dir is not None:
            disk = _resolve_name(Path(image_dir), name)
            names.append(disk)
            sizes.append(image_size(Path(image_dir) / disk))
        else:
            raise DgclocError(f"no image size for NVM image {name!r}: give image_dir or "
                              "image_sizes")
    wh = np.array(sizes, dtype=np.float64).reshape(-1, 2)
    cameras = {}
    for i, (f, (w, h), r) in enumerate(zip(nvm.focal, wh, nvm.radial, strict=True)):
        try:
            cameras[i + 1] = Camera("SIMPLE_RADIAL", int(w), int(h), (f, w / 2, h / 2, -r))
        except ValueError as err:
            raise DgclocError(f"NVM camera of image {names[i]!r}: {err}") from None
    order = np.lexsort((np.arange(len(nvm.obs_image)), nvm.obs_image))
    counts = np.bincount(nvm.obs_image, minlength=len(names))
    poses = [nvm.cam_from_world(i) for i in range(len(names))]
    return ModelArrays(
        cameras=cameras,
        image_ids=np.arange(1, len(names) + 1, dtype=np.int64),
        image_names=names,
        image_camera_ids=np.arange(1, len(names) + 1, dtype=np.int64),
        qvec=np.array([p.quat_wxyz for p in poses]).reshape(-1, 4),
        tvec=np.array([p.translation for p in poses]).reshape(-1, 3),
        point_ids=np.arange(1, len(nvm.xyz) + 1, dtype=np.int64),
        xyz=nvm.xyz,
        rgb=nvm.rgb,
        error=np.zeros(len(nvm.xyz)),
        kp_offsets=_csr(counts),
        kp_xy=nvm.obs_xy[order] + wh[nvm.obs_image[order]] / 2,
        kp_point=nvm.obs_point[order],
    )


def import_nvm(
    nvm_path: Path,
    out_dir: Path,
    image_dir: Path | None = None,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    model_index: int | None = None,
) -> Path:
    """Write an NVM model as a binary COLMAP model (the largest one unless ``model_index``)."""
    models = read_nvm(nvm_path)
    if model_index is None:
        model_index = int(np.argmax([len(m.names) for m in models]))
    if not 0 <= model_index < len(models):
        raise DgclocError(f"model {model_index} requested, the file has {len(models)}",
                          nvm_path)
    return nvm_to_model(models[model_index], image_dir, image_sizes).write(out_dir)


def write_nvm(path: Path, models: Sequence[ModelArrays]) -> None:
    """NVM_V3 of SIMPLE_RADIAL / pinhole models, as COLMAP's ExportNVM writes it."""
    parts = ["NVM_V3\n"]
    for model in models:
        cam_lines = []
        for i, name in enumerate(model.image_names):
            cam = model.camera(i)
            if cam.model not in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE"):
                raise DgclocError(f"NVM stores SIMPLE_RADIAL or pinhole cameras, not "
                                  f"{cam.model} ({name})")
            k = -cam.params[3] if cam.model == "SIMPLE_RADIAL" else 0.0
            pose = model.cam_from_world(i)
            values = [cam.mean_focal, *pose.quat_wxyz, *pose.origin_of_source, k, 0]
            cam_lines.append(" ".join([name, *_fmt(np.array(values))]) + "\n")
        kp_img = model.keypoint_image()
        has = np.flatnonzero(model.kp_point >= 0)
        order = has[np.argsort(model.kp_point[has], kind="stable")]
        pp = np.array([[model.camera(i).params[j] for j in _INTRINSICS[model.camera(i).model][2:]]
                       for i in range(model.num_images)]).reshape(-1, 2)
        rel = model.kp_xy[order] - pp[kp_img[order]]
        idx2d = np.arange(len(model.kp_point)) - np.repeat(model.kp_offsets[:-1],
                                                           np.diff(model.kp_offsets))
        elems = np.char.add(" ", _join_rows(np.c_[_fmt(kp_img[order]), _fmt(idx2d[order]),
                                                  _fmt(rel[:, 0]), _fmt(rel[:, 1])]))
        n_obs = np.bincount(model.kp_point[has], minlength=len(model.point_ids))
        heads = _join_rows(np.c_[_fmt(model.xyz[:, 0]), _fmt(model.xyz[:, 1]),
                                 _fmt(model.xyz[:, 2]), _fmt(model.rgb[:, 0]),
                                 _fmt(model.rgb[:, 1]), _fmt(model.rgb[:, 2]), _fmt(n_obs)])
        head_pos = _csr(n_obs)[:-1] + np.arange(len(heads))
        tokens = np.empty(len(heads) + len(elems), dtype=object)
        is_head = np.zeros(len(tokens), bool)
        is_head[head_pos] = True
        tokens[head_pos] = np.char.add("\n", heads)
        tokens[~is_head] = elems
        parts += ["\n", f"{model.num_images}\n", *cam_lines, "\n", f"{len(heads)}",
                  "".join(tokens.tolist()), "\n"]
    parts.append("\n0\n")
    write_text_atomic(path, "".join(parts))
