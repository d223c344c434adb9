"""Reference SfM with pycolmap (COLMAP SIFT, exhaustive matching).

* :func:`reconstruct` — incremental mapping, where a scene comes without a model (the bundled
  demo): the model gives the ground-truth poses and the 3D points.
* :func:`triangulate` — points from *known* poses, as Sattler et al. built the 7Scenes SfM
  models hloc uses; the poses are kept exactly.

Both use COLMAP's own features, independent of the keypoints dgcloc extracts, as a real
scene's reference model would be.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import pycolmap
from rich.console import Console
from rich.progress import track

from .errors import DgclocError
from .geometry import Camera, Rigid3d


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """Silence COLMAP's INFO logging for the duration."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _features_and_matches(
    database: Path, image_dir: Path, names: Sequence[str] | None, mode: pycolmap.CameraMode,
    num_threads: int, max_image_size: int = 1600, progress: bool = False,
) -> None:
    """COLMAP SIFT and exhaustive matching; with ``progress``, extraction runs in chunks of
    images under a progress bar (the same features: each image is extracted on its own)."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.max_image_size = max_image_size
    chunks = [list(names or [])]
    if progress and names:
        chunks = [list(names[i:i + 16]) for i in range(0, len(names), 16)]
    for chunk in track(chunks, description="COLMAP SIFT", disable=not progress):
        pycolmap.extract_features(
            database, image_dir, image_names=chunk, camera_mode=mode,
            extraction_options=extraction,
        )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    with _status("COLMAP exhaustive matching", progress):
        pycolmap.match_exhaustive(database, matching_options=matching)


def _status(message: str, show: bool):
    return Console().status(message) if show else contextlib.nullcontext()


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
    with quiet_colmap():
        _features_and_matches(database, image_dir, None, pycolmap.CameraMode.PER_IMAGE,
                              num_threads)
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


def triangulate(
    image_dir: Path,
    cameras: Mapping[str, Camera],
    poses: Mapping[str, Rigid3d],
    output_dir: Path,
    num_threads: int = 1,
    progress: bool = False,
) -> pycolmap.Reconstruction:
    """Triangulate a COLMAP model of the images ``cameras`` names from their known
    ``cam_from_world`` poses, written to ``output_dir`` (cameras/images/points3D.bin).

    COLMAP SIFT at full resolution, exhaustive matching, then COLMAP's point triangulator with
    the poses and intrinsics held fixed (the ground truth stays the ground truth).
    """
    names = list(cameras)
    if not names:
        raise DgclocError("no images to triangulate", image_dir)
    absent = [n for n in names if n not in poses]
    if absent:
        raise DgclocError(f"{len(absent)} images have no pose (e.g. {absent[0]!r})", image_dir)
    missing = [n for n in names if not (Path(image_dir) / n).is_file()]
    if missing:
        raise DgclocError(f"{len(missing)} images not found (e.g. {missing[0]!r})", image_dir)
    output_dir = Path(output_dir)
    scratch = output_dir.parent / f".{output_dir.name}.scratch"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    database_path = scratch / "database.db"
    size = max(max(c.width, c.height) for c in cameras.values())
    with quiet_colmap():
        _features_and_matches(database_path, image_dir, names, pycolmap.CameraMode.PER_IMAGE,
                              num_threads, max_image_size=size, progress=progress)
        reconstruction = pycolmap.Reconstruction()
        database = pycolmap.Database.open(database_path)
        try:
            for image in database.read_all_images():
                camera = cameras[image.name].to_pycolmap()
                camera.camera_id = image.camera_id
                database.update_camera(camera)
                reconstruction.add_camera_with_trivial_rig(camera)
                reconstruction.add_image_with_trivial_frame(
                    pycolmap.Image(name=image.name, camera_id=image.camera_id,
                                   image_id=image.image_id),
                    poses[image.name].to_pycolmap(),
                )
        finally:
            database.close()
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = num_threads
        output_dir.mkdir(parents=True, exist_ok=True)
        with _status("COLMAP triangulation (poses fixed)", progress):
            model = pycolmap.triangulate_points(
                reconstruction, database_path, image_dir, output_dir, options=options
            )
    shutil.rmtree(scratch, ignore_errors=True)
    if model.num_points3D() == 0:
        raise DgclocError("triangulation produced no 3D points (too few feature matches)",
                          image_dir)
    return model
