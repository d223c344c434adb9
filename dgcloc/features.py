"""Stage 1 — extract keypoints with the RGB colour at each keypoint.

SIFT comes from OpenCV on the full-resolution grayscale image, as in the DGC-GNN
reference (``SIFT_create``). Keypoints are de-duplicated (OpenCV emits one keypoint per
orientation at the same location) and, as the reference loader does with ``np.unique``,
sorted lexicographically by (x, y); the matcher's k-means seeding depends on that order.
Colour = RGB of the nearest pixel (coordinates rounded), which the reference leaves
unspecified (spec §1.3, §8.1). OpenCV's precise upscaling is on, so keypoints follow
hloc's convention ((0, 0) = centre of the top-left pixel) without the +0.25 px bias of
OpenCV's default first octave.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from rich.progress import track

from .errors import DgclocError
from .io.atomic import atomic_path
from .io.features import Features, list_h5_names, open_h5, write_features

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")


@dataclass(frozen=True)
class ExtractConfig:
    max_keypoints: int = 1024
    keep_descriptors: bool = True
    # OpenCV defaults; contrast 0.04 / edge 10 / sigma 1.6 as in Lowe's paper.
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6


confs: dict[str, ExtractConfig] = {
    "sift": ExtractConfig(),
    "sift-nodesc": ExtractConfig(keep_descriptors=False),
}


def read_image_rgb(path: Path) -> np.ndarray:
    """Read an image as RGB uint8, or raise a one-line error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("image not found", path)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise DgclocError("cannot read image (empty, truncated or not an image)", path)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def sample_colors(image_rgb: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """RGB at the nearest pixel of each keypoint (hloc pixel convention)."""
    h, w = image_rgb.shape[:2]
    cols = np.clip(np.rint(keypoints[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.rint(keypoints[:, 1]).astype(int), 0, h - 1)
    return image_rgb[rows, cols].astype(np.uint8)


def extract_sift(image_rgb: np.ndarray, conf: ExtractConfig) -> Features:
    gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(
        nfeatures=0,
        contrastThreshold=conf.contrast_threshold,
        edgeThreshold=conf.edge_threshold,
        sigma=conf.sigma,
        # Without it OpenCV's 2x upsampled first octave shifts every keypoint by +0.25 px.
        enable_precise_upscale=True,
    )
    cv_kps, desc = sift.detectAndCompute(gray, None)
    h, w = gray.shape
    if not cv_kps:
        empty = np.zeros((0,), np.float32)
        return Features(
            np.zeros((0, 2), np.float32), empty, np.zeros((0, 3), np.uint8), (w, h),
            np.zeros((0, 128), np.float32) if conf.keep_descriptors else None, empty, empty,
        )
    xy = np.array([k.pt for k in cv_kps], dtype=np.float32)
    response = np.array([k.response for k in cv_kps], dtype=np.float32)
    size = np.array([k.size for k in cv_kps], dtype=np.float32)
    angle = np.array([k.angle for k in cv_kps], dtype=np.float32)
    # Strongest first, so de-duplication keeps the strongest orientation of a location.
    order = np.argsort(-response, kind="stable")
    _, first = np.unique(xy[order], axis=0, return_index=True)
    strongest = order[first]
    strongest = strongest[np.argsort(-response[strongest], kind="stable")][: conf.max_keypoints]
    # Lexicographic (x, y) order, as the reference loader's np.unique produces.
    keep = strongest[np.lexsort((xy[strongest, 1], xy[strongest, 0]))]
    keypoints = xy[keep]
    return Features(
        keypoints=keypoints,
        scores=response[keep],
        colors=sample_colors(image_rgb, keypoints),
        image_size=(w, h),
        descriptors=desc[keep].astype(np.float32) if conf.keep_descriptors else None,
        scales=size[keep] / 2.0,
        oris=np.deg2rad(angle[keep]),
    )


def extract_image(path: Path, conf: ExtractConfig) -> Features:
    features = extract_sift(read_image_rgb(path), conf)
    if len(features) == 0:
        raise DgclocError("no keypoints detected in image", path)
    return features


def list_images(image_dir: Path) -> list[str]:
    """Image names relative to the image root, sorted."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise DgclocError("image folder not found", image_dir)
    return sorted(
        p.relative_to(image_dir).as_posix()
        for p in image_dir.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    )


def main(
    image_dir: Path,
    feature_path: Path,
    names: list[str] | None = None,
    conf: ExtractConfig | str = "sift",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Extract features of ``names`` (default: every image under ``image_dir``).

    Images already in ``feature_path`` are skipped unless ``overwrite``. The file is
    updated through a temporary copy, so an error mid-way leaves the old file intact.
    """
    conf = confs[conf] if isinstance(conf, str) else conf
    image_dir, feature_path = Path(image_dir), Path(feature_path)
    names = list_images(image_dir) if names is None else list(names)
    if not names:
        raise DgclocError("no images found", image_dir)
    done = set() if overwrite else set(list_h5_names(feature_path))
    todo = [n for n in names if n not in done]
    if not todo:
        return feature_path
    with atomic_path(feature_path) as tmp:
        if feature_path.exists():
            shutil.copyfile(feature_path, tmp)
        with open_h5(tmp, "a") as fd:
            for name in track(todo, description="extract", disable=not progress):
                write_features(fd, name, extract_image(image_dir / name, conf))
    return feature_path


def with_max_keypoints(conf: ExtractConfig, max_keypoints: int) -> ExtractConfig:
    return replace(conf, max_keypoints=max_keypoints)
