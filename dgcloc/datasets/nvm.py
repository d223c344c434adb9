"""The VisualSFM NVM_V3 reader and its conversion to :class:`ModelArrays`.

NVM (``reconstruction.nvm`` of Cambridge Landmarks, Aachen's ``aachen_cvpr2018_db.nvm``)
follows VisualSFM and the conventions of COLMAP's ``Reconstruction::ExportNVM``:

* camera line ``name f qw qx qy qz cx cy cz r 0``: quaternion of the world→camera rotation,
  camera **centre** c (so t = −R c), radial distortion r;
* point line ``x y z r g b n (image feature x y)×n``, 2D measurements relative to the
  principal point, taken as the image centre (w/2, h/2) in COLMAP's pixel convention;
* VisualSFM undistorts measurements (x_u = x_d (1 + r |x_d|²), normalised coordinates)
  while COLMAP distorts projections, so SIMPLE_RADIAL k = −r, the first-order inverse
  that ExportNVM also writes. A COLMAP → NVM → COLMAP round trip is exact (the tests write
  NVM files as ExportNVM does: ``tests/builders.write_nvm``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d, quat_wxyz_to_rotmat
from .flat_text import (
    csr_offsets,
    data_lines,
    parse_flat_floats,
    parse_floats,
)
from .model_arrays import ModelArrays, image_size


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
    flat = parse_flat_floats(split, path)
    starts = csr_offsets(ntok)[:-1]
    n_meas = flat[starts + 6]
    bad = np.flatnonzero((n_meas != np.round(n_meas)) | (ntok != 7 + 4 * n_meas))
    if len(bad):
        raise DgclocError(f"line {numbers[bad[0]]}: {int(ntok[bad[0]])} values do not match "
                          f"its {flat[starts[bad[0]] + 6]:g} measurements", path)
    n_meas = n_meas.astype(np.int64)
    xyz = flat[starts[:, None] + np.arange(3)]
    rgb = flat[starts[:, None] + np.arange(3, 6)]
    first = np.repeat(starts + 7, n_meas)
    within = np.arange(int(n_meas.sum())) - np.repeat(csr_offsets(n_meas)[:-1], n_meas)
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
    rows = data_lines(path)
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
            values.append(parse_floats(tok[1:10], path, number))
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
        kp_offsets=csr_offsets(counts),
        kp_xy=nvm.obs_xy[order] + wh[nvm.obs_image[order]] / 2,
        kp_point=nvm.obs_point[order],
    )
