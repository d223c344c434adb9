"""Reference SfM with pycolmap (COLMAP SIFT, exhaustive matching, incremental mapping).

Used where a scene comes without a model, e.g. the bundled demo: the model gives the
ground-truth poses and the 3D points. It is built with COLMAP's own features, independent
of the keypoints dgcloc extracts, as a real scene's reference model would be.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from pathlib import Path

import pycolmap

from .errors import DgclocError


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """Silence COLMAP's INFO logging for the duration."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def reconstruct(image_dir: Path, output_dir: Path, seed: int = 0, num_threads: int = 1) -> Path:
    """Build (or reuse) ``output_dir/model`` from all images in ``image_dir``.

    One thread by default: COLMAP's multi-threaded stages are not reproducible, and the
    demo's ground truth should be the same on every run.
    """
    output_dir = Path(output_dir)
    model_dir = output_dir / "model"
    if (model_dir / "images.bin").exists():
        return model_dir
    scratch = output_dir / "scratch"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    database = scratch / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.max_image_size = 1600
    with quiet_colmap():
        pycolmap.extract_features(
            database, image_dir, camera_mode=pycolmap.CameraMode.PER_IMAGE,
            extraction_options=extraction,
        )
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = num_threads
        pycolmap.match_exhaustive(database, matching_options=matching)
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = seed
        options.num_threads = num_threads
        models = pycolmap.incremental_mapping(database, image_dir, scratch / "sparse", options)
    if not models:
        raise DgclocError("SfM failed: no model could be reconstructed", image_dir)
    best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    model_dir.mkdir(parents=True, exist_ok=True)
    best.write(model_dir)
    shutil.rmtree(scratch, ignore_errors=True)
    return model_dir
