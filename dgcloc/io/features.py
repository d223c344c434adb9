"""hloc-compatible ``features.h5``: one group per image name, plus a ``colors`` dataset.

Layout per image (names containing ``/`` become nested groups, as in hloc):
``keypoints`` (N, 2) float32 pixels, (0, 0) = centre of the top-left pixel; ``scores`` (N,);
``image_size`` (2,) = (width, height); ``colors`` (N, 3) uint8 RGB;
``descriptors`` (128, N) when kept; ``scales`` and ``oris`` (N,) for SIFT.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import DgclocError
from ..geometry import Camera
from ..provenance import Provenance, read_h5_file
from .h5 import open_h5


@dataclass
class Features:
    """Local features of one image."""

    keypoints: np.ndarray  # (N, 2) float32
    scores: np.ndarray  # (N,) float32
    colors: np.ndarray  # (N, 3) uint8 RGB
    image_size: tuple[int, int]  # (width, height)
    descriptors: np.ndarray | None = None  # (N, 128) float32, row per keypoint in memory
    scales: np.ndarray | None = None
    oris: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keypoints)


def list_h5_names(path: Path) -> list[str]:
    """Image names in a features file (parents of its datasets, as hloc recovers them)."""
    path = Path(path)
    if not path.exists():
        return []
    names: set[str] = set()
    with open_h5(path, "r") as fd:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                names.add(name.rsplit("/", 1)[0])

        fd.visititems(visit)
    return sorted(names)


def features_provenance(path: Path) -> Provenance:
    """The extraction settings a features file records (refused when it records none)."""
    return read_h5_file(path, "extract")


def check_image_size(name: str, camera: Camera, features: Features, path: Path) -> None:
    """A query camera must describe the image its keypoints were detected in."""
    size = (camera.width, camera.height)
    if tuple(features.image_size) != size:
        raise DgclocError(
            f"query {name!r}: the query list gives a {size[0]}x{size[1]} camera, but the image "
            f"was {features.image_size[0]}x{features.image_size[1]} when extracted", path)


def write_features(fd: h5py.File, name: str, features: Features) -> None:
    """Write (replacing) one image's group into an open file."""
    if name in fd:
        del fd[name]
    grp = fd.create_group(name)
    grp.create_dataset("keypoints", data=features.keypoints.astype(np.float32))
    grp.create_dataset("scores", data=features.scores.astype(np.float32))
    grp.create_dataset("colors", data=features.colors.astype(np.uint8))
    grp.create_dataset("image_size", data=np.asarray(features.image_size, dtype=np.int64))
    if features.descriptors is not None:
        grp.create_dataset("descriptors", data=features.descriptors.T.astype(np.float32))
    if features.scales is not None:
        grp.create_dataset("scales", data=features.scales.astype(np.float32))
    if features.oris is not None:
        grp.create_dataset("oris", data=features.oris.astype(np.float32))


def read_features(path: Path, name: str, with_descriptors: bool = True) -> Features:
    with open_h5(path, "r") as fd:
        return _read_group(fd, path, name, with_descriptors)


def read_features_many(
    path: Path, names: Iterable[str], with_descriptors: bool = True
) -> dict[str, Features]:
    with open_h5(path, "r") as fd:
        return {name: _read_group(fd, path, name, with_descriptors) for name in names}


def _array(grp: h5py.Group, key: str, path: Path, name: str, shape: tuple) -> np.ndarray:
    """``grp[key]`` checked to be numbers of the expected shape (None: any length), so a
    corrupt or foreign file is one line naming it, not a traceback in a later stage."""
    data = grp[key][()]
    fits = data.ndim == len(shape) and all(s in (None, d)
                                           for s, d in zip(shape, data.shape, strict=True))
    if not fits or not np.issubdtype(data.dtype, np.number):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise DgclocError(f"corrupt features of {name!r}: {key} is {data.dtype} of shape "
                          f"{data.shape}, expected numbers of shape {want}", path)
    if np.issubdtype(data.dtype, np.floating) and not np.all(np.isfinite(data)):
        raise DgclocError(f"corrupt features of {name!r}: {key} holds non-finite values", path)
    return data


def _read_group(fd: h5py.File, path: Path, name: str, with_descriptors: bool) -> Features:
    if name not in fd or "keypoints" not in fd[name]:
        raise DgclocError(f"image {name!r} is not in the features file", path)
    grp = fd[name]
    keypoints = _array(grp, "keypoints", path, name, (None, 2)).astype(np.float32)
    n = len(keypoints)
    if "colors" not in grp:
        raise DgclocError(f"image {name!r} has no 'colors' (extract with dgcloc)", path)
    colors = _array(grp, "colors", path, name, (n, 3)).astype(np.uint8)
    image_size = _array(grp, "image_size", path, name, (2,))
    if np.any(image_size <= 0):
        raise DgclocError(f"corrupt features of {name!r}: image_size {image_size.tolist()}", path)
    descriptors = None
    if with_descriptors and "descriptors" in grp:
        descriptors = _array(grp, "descriptors", path, name, (None, n)).T.astype(np.float32)
    scores = (_array(grp, "scores", path, name, (n,)).astype(np.float32) if "scores" in grp
              else np.ones(n, np.float32))
    return Features(
        keypoints=keypoints,
        scores=scores,
        colors=colors,
        image_size=tuple(int(v) for v in image_size),
        descriptors=descriptors,
        scales=grp["scales"][()] if "scales" in grp else None,
        oris=grp["oris"][()] if "oris" in grp else None,
    )
