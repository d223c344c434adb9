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


def reference_database(model_dir: Path) -> Path:
    """Where :func:`reconstruct` keeps the COLMAP database of ``model_dir`` (features and
    verified matches of every image), for :func:`triangulate` to reuse."""
    return Path(model_dir).parent / "database.db"


def reconstruct(image_dir: Path, output_dir: Path, seed: int = 0, num_threads: int = 1,
                single_camera: bool = False) -> Path:
    """Build (or reuse) ``output_dir/model`` from the images in ``image_dir``, keeping its
    database beside it (:func:`reference_database`).

    One thread by default: COLMAP's multi-threaded stages are not reproducible, and the
    demo's ground truth should be the same on every run. ``single_camera`` shares one camera
    between all images, for captures taken with one fixed lens whose files carry no focal
    length (per-image cameras then let the focal drift around the capture).
    """
    output_dir = Path(output_dir)
    model_dir = output_dir / "model"
    if (model_dir / "images.bin").exists():
        return model_dir
    scratch = output_dir / "scratch"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    database = scratch / "database.db"
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    with quiet_colmap():
        _features_and_matches(database, image_dir, None, mode, num_threads)
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = seed
        options.num_threads = num_threads
        models = pycolmap.incremental_mapping(database, image_dir, scratch / "sparse", options)
    if not models:
        raise DgclocError("SfM failed: no model could be reconstructed", image_dir)
    best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    model_dir.mkdir(parents=True, exist_ok=True)
    best.write(model_dir)
    database.replace(reference_database(model_dir))
    shutil.rmtree(scratch, ignore_errors=True)
    return model_dir


def _subset_database(source: Path, target: Path, names: Sequence[str]) -> None:
    """A copy of the COLMAP database ``source`` in which only the images ``names`` keep their
    matches: every pair that involves another image is deleted, so a held-out image adds no
    correspondence. A pair's features and matches do not depend on the other images, so this
    is what extracting and matching ``names`` alone gives, up to the random sampling of the
    two-view verification, without redoing either."""
    shutil.copyfile(source, target)
    database = pycolmap.Database.open(target)
    try:
        images = database.read_all_images()
        keep = set(names)
        missing = keep - {image.name for image in images}
        if missing:
            raise DgclocError(f"{len(missing)} images are not in the reference database "
                              f"(e.g. {sorted(missing)[0]!r})", source)
        dropped = [image.image_id for image in images if image.name not in keep]
        for dropped_id in dropped:
            for image in images:
                if image.image_id == dropped_id:
                    continue
                if database.exists_matches(dropped_id, image.image_id):
                    database.delete_matches(dropped_id, image.image_id)
                if database.exists_two_view_geometry(dropped_id, image.image_id):
                    database.delete_two_view_geometry(dropped_id, image.image_id)
    finally:
        database.close()


def triangulate(
    image_dir: Path,
    cameras: Mapping[str, Camera],
    poses: Mapping[str, Rigid3d],
    output_dir: Path,
    num_threads: int = 1,
    progress: bool = False,
    database: Path | None = None,
) -> pycolmap.Reconstruction:
    """Triangulate a COLMAP model of the images ``cameras`` names from their known
    ``cam_from_world`` poses, written to ``output_dir`` (cameras/images/points3D.bin).

    COLMAP SIFT at full resolution, exhaustive matching, then COLMAP's point triangulator with
    the poses and intrinsics held fixed (the ground truth stays the ground truth). With
    ``database`` (a :func:`reconstruct` database holding these images), its features and
    matches among ``cameras`` are reused instead of computed again.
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
        if database is None:
            _features_and_matches(database_path, image_dir, names,
                                  pycolmap.CameraMode.PER_IMAGE, num_threads,
                                  max_image_size=size, progress=progress)
        else:
            _subset_database(database, database_path, names)
        reconstruction = pycolmap.Reconstruction()
        db = pycolmap.Database.open(database_path)
        try:
            for image in db.read_all_images():
                if image.name not in cameras:
                    continue
                camera = cameras[image.name].to_pycolmap()
                camera.camera_id = image.camera_id
                db.update_camera(camera)
                if not reconstruction.exists_camera(image.camera_id):
                    reconstruction.add_camera_with_trivial_rig(camera)
                reconstruction.add_image_with_trivial_frame(
                    pycolmap.Image(name=image.name, camera_id=image.camera_id,
                                   image_id=image.image_id),
                    poses[image.name].to_pycolmap(),
                )
        finally:
            db.close()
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
