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
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from rich.progress import track

from .errors import DgclocError
from .io.atomic import atomic_path, check_output
from .io.features import (
    Features,
    features_provenance,
    list_h5_names,
    open_h5,
    write_features,
)
from .io.text import check_image_name
from .options import COUNT, POSITIVE, bounded, check_fields
from .provenance import Provenance, describe_change, write_h5

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")


DETECTORS = ("sift", "xfeat")
# Bytes of one stored descriptor, as a descriptor-based map keeps it: SIFT's 128 bins as uint8
# (COLMAP's database), XFeat's 64 values as float16 (hloc's features.h5).
DESCRIPTOR_BYTES = {"sift": 128, "xfeat": 64 * 2}
# The settings of each detector (the others' are not recorded, so they cannot tell two files
# apart); a SIFT file records no detector name, as files from before XFeat did.
_SETTINGS = {
    "sift": ("max_keypoints", "keep_descriptors", "contrast_threshold", "edge_threshold",
             "sigma"),
    "xfeat": ("detector", "max_keypoints", "keep_descriptors", "resize_max",
              "detection_threshold"),
}


@dataclass(frozen=True)
class ExtractConfig:
    detector: str = "sift"  # sift (OpenCV) | xfeat (dgcloc[learned], dgcloc/learned.py)
    max_keypoints: int = bounded(1024, COUNT)
    keep_descriptors: bool = True
    # SIFT: OpenCV defaults; contrast 0.04 / edge 10 / sigma 1.6 as in Lowe's paper.
    contrast_threshold: float = bounded(0.04, POSITIVE)
    edge_threshold: float = bounded(10.0, POSITIVE)
    sigma: float = bounded(1.6, POSITIVE)
    # XFeat: longer image side the network sees (keypoints are in full-resolution pixels)
    # and its heatmap threshold (the authors' default).
    resize_max: int = bounded(1600, COUNT, "--resize-max")
    detection_threshold: float = bounded(0.05, POSITIVE)

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise DgclocError(f"--detector must be one of {', '.join(DETECTORS)}, got "
                              f"{self.detector!r}")
        check_fields(self)

    def settings(self) -> dict:
        """What the features depend on, as recorded in features.h5."""
        return {k: v for k, v in asdict(self).items() if k in _SETTINGS[self.detector]}


confs: dict[str, ExtractConfig] = {
    "sift": ExtractConfig(),
    "sift-nodesc": ExtractConfig(keep_descriptors=False),
    "xfeat": ExtractConfig(detector="xfeat"),
}


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Features are extracted at full resolution; SIFT's scale space of a 64-megapixel photo takes
# about 4 GB. A small file can declare a far larger image (a 1 MB PNG of 20000 x 20000 zeros).
MAX_MEGAPIXELS = 64


# OpenCV's image warps (SIFT's pyramid) index pixels with 16-bit integers.
MAX_SIDE = 32766


def _declared_size(data: bytes) -> tuple[int, int] | None:
    """The (width, height) an image file's header declares, read without decoding it; None
    when the header is not one Pillow reads (OpenCV then decodes or refuses it)."""
    import io
    import re
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:
                return image.size
    except Image.DecompressionBombError as err:  # Pillow says the size it refused
        found = re.search(r"\((\d+) pixels\)", str(err))
        pixels = int(found.group(1)) if found else Image.MAX_IMAGE_PIXELS * 2 + 1
        return pixels, 1  # the count is all Pillow says: refused as too many pixels
    except Exception:  # not an image Pillow knows: OpenCV's decoder has the last word
        return None


def _size_problem(size: tuple[int, int] | None) -> str | None:
    if size is None:
        return None
    width, height = size
    if width * height > MAX_MEGAPIXELS * 1e6:
        return (f"the image is {width * height / 1e6:.0f} megapixels, more than the "
                f"{MAX_MEGAPIXELS} dgcloc decodes (features are extracted at full resolution): "
                "downscale it")
    if max(width, height) > MAX_SIDE:
        return (f"the image is {width} x {height} px; OpenCV's SIFT takes sides up to "
                f"{MAX_SIDE} px: downscale it")
    return None


def _truncation(data: bytes) -> str | None:
    """Why a JPEG or PNG file looks cut short, from its bytes alone.

    OpenCV may decode a truncated JPEG without error (grey rows at the bottom). Byte
    stuffing keeps the markers FF D9 (end of image) and FF DA (start of scan) out of
    entropy-coded data, so a complete JPEG has an end marker after its last scan, even with
    bytes appended. A PNG is complete once the chain of chunks reaches IEND.
    """
    if data.startswith(b"\xff\xd8"):
        last_scan = data.rfind(b"\xff\xda")
        if last_scan < 0 or data.find(b"\xff\xd9", last_scan + 2) < 0:
            return "the file ends before the end of its JPEG data"
    elif data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR":
        offset = len(_PNG_SIGNATURE)
        while offset + 8 <= len(data):
            if data[offset + 4 : offset + 8] == b"IEND":
                return None
            offset += 12 + int.from_bytes(data[offset : offset + 4], "big")
        return "the file ends before the end of its PNG data"
    return None


def read_image_rgb(path: Path) -> np.ndarray:
    """Read an image as RGB uint8, or raise a one-line error naming the file."""
    path = Path(path)
    try:
        if not path.is_file():
            raise DgclocError("image not found", path)
        data = path.read_bytes()
    except OSError as err:
        raise DgclocError(f"cannot read image: {err.strerror or err}", path) from None
    # Checked before decoding, which would print the decoder's own warnings to stderr.
    problem = _truncation(data)
    if problem is not None:
        raise DgclocError(f"truncated image: {problem}", path)
    problem = _size_problem(_declared_size(data))
    if problem is not None:
        raise DgclocError(problem, path)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if image is None or image.size == 0:
        raise DgclocError("cannot read image (empty, truncated or not an image)", path)
    problem = _size_problem((image.shape[1], image.shape[0]))  # a format Pillow did not read
    if problem is not None:
        raise DgclocError(problem, path)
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


def extract_learned(image_rgb: np.ndarray, conf: ExtractConfig) -> Features:
    """XFeat keypoints in the same layout as SIFT's: lexicographic (x, y) order, RGB at each."""
    from .learned import extract_xfeat

    xy, scores, desc = extract_xfeat(image_rgb, conf.max_keypoints, conf.resize_max,
                                     conf.detection_threshold)
    keep = np.lexsort((xy[:, 1], xy[:, 0]))
    h, w = image_rgb.shape[:2]
    return Features(keypoints=xy[keep], scores=scores[keep],
                    colors=sample_colors(image_rgb, xy[keep]), image_size=(w, h),
                    descriptors=desc[keep] if conf.keep_descriptors else None)


def extract_features(image_rgb: np.ndarray, conf: ExtractConfig) -> Features:
    if conf.detector == "xfeat":
        return extract_learned(image_rgb, conf)
    return extract_sift(image_rgb, conf)


def extract_image(path: Path, conf: ExtractConfig) -> Features:
    features = extract_features(read_image_rgb(path), conf)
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


def provenance(image_dir: Path, conf: ExtractConfig) -> Provenance:
    """What a features file is made from: the extraction settings and the image root."""
    return Provenance.create(
        "extract", {"config": conf.settings(),
                    "image_root": Path(image_dir).resolve().as_posix()})


def main(
    image_dir: Path,
    feature_path: Path,
    names: list[str] | None = None,
    conf: ExtractConfig | str = "sift",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Extract features of ``names`` (default: every image under ``image_dir``).

    Images already in ``feature_path`` are skipped unless ``overwrite``. A file extracted
    with other settings (or from another image root) is refused, and with ``overwrite``
    replaced by a fresh one, so features of two configurations never share a file. The
    file is updated through a temporary copy, so an error mid-way leaves the old file intact.
    """
    conf = confs[conf] if isinstance(conf, str) else conf
    if conf.detector != "sift":
        from .learned import require_xfeat

        require_xfeat()  # a missing extra is said before any file is touched
    image_dir, feature_path = Path(image_dir), check_output(feature_path)
    names = list_images(image_dir) if names is None else [check_image_name(n) for n in names]
    if not names:
        raise DgclocError("no images found", image_dir)
    prov = provenance(image_dir, conf)
    keep_existing = feature_path.exists()
    if keep_existing:
        try:
            existing = features_provenance(feature_path)
            change = describe_change(existing.settings, prov.settings)
        except DgclocError as err:
            if not overwrite:
                raise DgclocError(f"{err}; give --overwrite to re-extract it") from None
            change = "unknown settings"
        if change:
            if not overwrite:
                raise DgclocError(
                    f"already holds features extracted with other settings ({change}): give "
                    "--overwrite to re-extract every image, or another output file",
                    feature_path)
            keep_existing = False
    done = set(list_h5_names(feature_path)) if keep_existing and not overwrite else set()
    todo = [n for n in names if n not in done]
    if not todo:
        return feature_path
    with atomic_path(feature_path) as tmp:
        if keep_existing:
            shutil.copyfile(feature_path, tmp)
        with open_h5(tmp, "a" if keep_existing else "w") as fd:
            write_h5(fd, prov)
            for name in track(todo, description="extract", disable=not progress):
                write_features(fd, name, extract_image(image_dir / name, conf))
    return feature_path


def detector_of(settings: dict) -> str:
    """The detector a features file's provenance settings name (older files: SIFT)."""
    return settings.get("config", {}).get("detector", "sift")


def with_max_keypoints(conf: ExtractConfig, max_keypoints: int) -> ExtractConfig:
    return replace(conf, max_keypoints=max_keypoints)
