"""Reading COLMAP models: refused in one line when a folder holds none, a binary file is
truncated, or the model has no points or no registered images."""

from __future__ import annotations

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


# The smallest record of each binary model file (COLMAP's layout), e.g. a 3D point with an
# empty track: id 8 + xyz 24 + rgb 3 + error 8 + track length 8 bytes.
MIN_RECORD_BYTES = {"cameras.bin": 32, "images.bin": 74, "points3D.bin": 51}


def _check_binary_counts(model_dir: Path) -> None:
    """Refuse a binary file whose record count cannot fit in it (truncated, or not COLMAP's).

    pycolmap trusts the count in the header: a truncated points3D.bin makes it allocate for
    the count it reads and fail after minutes, instead of at once.
    """
    for name, record in MIN_RECORD_BYTES.items():
        path = model_dir / name
        if not path.is_file():
            continue
        size = path.stat().st_size
        with open(path, "rb") as f:
            header = f.read(8)
        count = int.from_bytes(header, "little") if len(header) == 8 else None
        if count is None or 8 + count * record > size:
            raise DgclocError(f"truncated or not a COLMAP {name} ({size} bytes cannot hold "
                              f"{'its header' if count is None else f'{count} records'})",
                              path)
