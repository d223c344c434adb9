"""Reading COLMAP models: refused in one line when a folder holds none, a binary file is
truncated, or the model has no points or no registered images."""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from pathlib import Path

import pycolmap

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d


def read_model(model_dir: Path) -> pycolmap.Reconstruction:
    """A COLMAP model (binary or text) that has registered images and 3D points."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise DgclocError("COLMAP model folder not found", model_dir)
    if not any((model_dir / f"images.{ext}").exists() for ext in ("bin", "txt")):
        raise DgclocError("no COLMAP model here (expected images.bin or images.txt)", model_dir)
    _check_binary_counts(model_dir)
    try:
        rec = pycolmap.Reconstruction(model_dir)
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError on bad files
        raise DgclocError(f"cannot read COLMAP model ({err})", model_dir) from None
    if rec.num_points3D() == 0:
        raise DgclocError("COLMAP model has no 3D points", model_dir)
    if rec.num_reg_images() == 0:
        raise DgclocError("COLMAP model has no registered images", model_dir)
    return rec


def holdout_queries(
    model_dir: Path, names: Sequence[str], model: pycolmap.Reconstruction | None = None
) -> tuple[dict[str, Camera], dict[str, Rigid3d]]:
    """Cameras and model poses of images held out of a model, as queries + ground truth.

    ``model`` is the model already read from ``model_dir``, so a run reads it once.
    """
    rec = model if model is not None else read_model(model_dir)
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    cameras, poses = {}, {}
    for name in names:
        if name not in by_name:
            raise DgclocError(f"held-out image {name!r} is not registered in the model", model_dir)
        im = by_name[name]
        cameras[name] = Camera.from_pycolmap(rec.cameras[im.camera_id])
        poses[name] = Rigid3d.from_pycolmap(im.cam_from_world())
    return cameras, poses


# Parameters per camera model id (COLMAP's models.h), for checking cameras.bin's layout.
CAMERA_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16,
                 12: 4, 13: 5, 14: 3, 15: 4, 16: 6, 17: 2}


class _Layout:
    """A cursor over a binary model file that refuses reading past its end."""

    def __init__(self, path: Path):
        self.path, self.data, self.offset = path, path.read_bytes(), 0

    def fail(self, why: str):
        raise DgclocError(f"truncated or not a COLMAP {self.path.name} ({why}; "
                          f"{len(self.data)} bytes)", self.path)

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.offset + size > len(self.data):
            self.fail(f"it ends inside a record, at byte {self.offset}")
        values = struct.unpack_from(fmt, self.data, self.offset)
        self.offset += size
        return values

    def skip(self, count: int, record: int, what: str) -> None:
        if count > (len(self.data) - self.offset) // record:
            self.fail(f"a record at byte {self.offset} claims {count} {what}, more than the file "
                      "holds")
        self.offset += count * record

    def name(self) -> None:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            self.fail("an image name has no end")
        self.offset = end + 1

    def done(self) -> None:
        if self.offset != len(self.data):
            self.fail(f"{len(self.data) - self.offset} bytes follow its last record")


def _check_cameras(f: _Layout) -> None:
    (count,) = f.take("<Q")
    for _ in range(count):
        _, model, width, height = f.take("<IiQQ")
        if model not in CAMERA_PARAMS:
            f.fail(f"unknown camera model id {model}")
        params = f.take(f"<{CAMERA_PARAMS[model]}d")
        if not (width and height) or not all(math.isfinite(p) for p in params):
            f.fail(f"a camera of {width} x {height} pixels with parameters {params}")
    f.done()


def _check_images(f: _Layout) -> None:
    (count,) = f.take("<Q")
    for _ in range(count):
        f.take("<I7dI")  # id, cam_from_world (quaternion, translation), camera id
        f.name()
        (points,) = f.take("<Q")
        f.skip(points, 24, "keypoints")  # x, y, point3D id
    f.done()


def _check_points(f: _Layout) -> None:
    (count,) = f.take("<Q")
    for _ in range(count):
        f.take("<Q3d3Bd")  # id, xyz, rgb, error
        (track,) = f.take("<Q")
        f.skip(track, 8, "observations")  # image id, point2D index
    f.done()


def _check_binary_counts(model_dir: Path) -> None:
    """Walk each binary model file's records before pycolmap reads it: pycolmap trusts every
    count it reads, so a truncated file or one corrupt track length makes it allocate for
    that count (6 GB in 40 s) or read the next record's bytes as this one's (cy = 959.5 from
    a cameras.bin 7 bytes short), instead of failing."""
    for name, check in (("cameras.bin", _check_cameras), ("images.bin", _check_images),
                        ("points3D.bin", _check_points)):
        path = model_dir / name
        if path.is_file():
            check(_Layout(path))
