"""Microsoft 7-Scenes: the hloc SfM route and GoMatch's depth route.

Raw layout (``<root>/<scene>/``): ``seq-XX/frame-XXXXXX.color.png`` (``.jpg`` in some
copies, e.g. kapture's), ``frame-XXXXXX.depth.png`` (uint16 mm, 0 / 65535 invalid),
``frame-XXXXXX.pose.txt`` (4×4 camera→world), and ``TrainSplit.txt`` / ``TestSplit.txt``
with lines ``sequence1``. Image names are ``seq-XX/frame-XXXXXX.color.<ext>`` relative to
``<root>/<scene>``, with the extension found on disk.

* **SfM (hloc)**: Sattler's ``<root>/7scenes_sfm_triangulated/<scene>/triangulated``
  model with ``list_test.txt``; the reference model is that model minus the test images
  (written to the work directory); queries and ground truth are the test images' cameras
  and poses in the same model; pairs are DenseVLAD top-10
  (``<root>/7scenes_densevlad_retrieval_top_10/<scene>_top10.txt``). Without Sattler's
  model, :func:`triangulate_scene` builds one the same way (COLMAP SIFT triangulated from the
  dataset's poses) in the same layout.
* **Depth (GoMatch)**: queries = test-split frames, db = train-split frames (or the frames
  of a DenseVLAD pair file), ground truth = ``pose.txt``, and the map from depth
  (:mod:`dgcloc.datasets.rgbd`).

:func:`read_frames` / :func:`scene_frames` are the one 7Scenes frame reader: the depth route
and the RGB-D training samples (:mod:`dgcloc.training.rgbd_samples`) both read their frames,
poses and calibration through them.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from functools import partial
from pathlib import Path
from typing import Literal

from ..errors import DgclocError
from ..geometry import Camera
from ..io.atomic import write_text_atomic
from ..io.text import pair_file, read_pairs
from ..scene import Scene
from .base import benchmark_scene
from .model_arrays import ModelArrays
from .rgbd import (
    CENTRED_7SCENES,
    GOMATCH_7SCENES,
    RGBDCalibration,
    RGBDFrame,
    build_depth_map,
    read_pose,
)

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
SFM_DIR = "7scenes_sfm_triangulated"
PAIRS_DIR = "7scenes_densevlad_retrieval_top_10"
NAME_STYLE = "seq-XX/frame-XXXXXX.color.<png|jpg as on disk>, relative to <root>/<scene>"
_FRAME = re.compile(r"^(seq-\d+)/(frame-\d+)\.color\.(png|jpg|jpeg)$")
_SEQUENCE = re.compile(r"^sequence\s*(\d+)$", re.IGNORECASE)

Default = Literal["default"]


def read_split(path: Path) -> list[str]:
    """``TrainSplit.txt`` / ``TestSplit.txt`` (``sequence1`` lines) → ``seq-01`` folders."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("split file not found", path)
    sequences = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        match = _SEQUENCE.match(line)
        if match is None:
            raise DgclocError(f"line {number}: expected 'sequenceN', got {line!r}", path)
        sequences.append(f"seq-{int(match.group(1)):02d}")
    if not sequences:
        raise DgclocError("split file lists no sequence", path)
    return sequences


def frame_key(name: str) -> str:
    """``seq-01/frame-000000`` of a colour-frame name (any image extension)."""
    match = _FRAME.match(name)
    if match is None:
        raise DgclocError(f"not a 7Scenes colour frame name: {name!r} (expected "
                          "seq-XX/frame-XXXXXX.color.png)")
    return f"{match.group(1)}/{match.group(2)}"


def list_frames(scene_dir: Path, sequences: Iterable[str]) -> list[str]:
    """Colour frames of the sequences, as image names relative to ``scene_dir``."""
    scene_dir = Path(scene_dir)
    names = []
    for seq in sequences:
        folder = scene_dir / seq
        if not folder.is_dir():
            raise DgclocError(f"sequence folder {seq} not found (unzip {seq}.zip here)",
                              scene_dir)
        found = sorted(p.relative_to(scene_dir).as_posix() for p in folder.glob("frame-*.color.*")
                       if _FRAME.match(p.relative_to(scene_dir).as_posix()))
        if not found:
            raise DgclocError("no frame-XXXXXX.color.png in sequence folder", folder)
        names += found
    return names


def frame_file(scene_dir: Path, name: str, kind: Literal["depth", "pose"]) -> Path:
    ext = "depth.png" if kind == "depth" else "pose.txt"
    return Path(scene_dir) / f"{frame_key(name)}.{ext}"


def read_frames(
    scene_dir: Path, names: Iterable[str], calibration: RGBDCalibration = GOMATCH_7SCENES
) -> tuple[list[RGBDFrame], list[str]]:
    """The RGB-D frames of colour-frame names (depth map and ``pose.txt`` beside each), and
    the names left out because their ``pose.txt`` is not finite."""
    scene_dir = Path(scene_dir)
    frames, skipped = [], []
    for name in names:
        pose = read_pose(frame_file(scene_dir, name, "pose"))
        if pose is None:
            skipped.append(name)
            continue
        frames.append(RGBDFrame(name, scene_dir / name, frame_file(scene_dir, name, "depth"),
                                pose, calibration, scene_dir.name))
    return frames, skipped


def scene_frames(
    scene_dir: Path, sequences: Iterable[str] | None = None,
    calibration: RGBDCalibration = GOMATCH_7SCENES,
) -> list[RGBDFrame]:
    """Every frame of the scene's sequences (all ``seq-*`` folders unless ``sequences``), as
    training reads them: a frame without a finite pose is an error, not a skip, so that the
    frame list (and the pair indices into it) is the scene's."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise DgclocError("7Scenes scene folder not found", scene_dir)
    if sequences is None:
        sequences = sorted(p.name for p in scene_dir.glob("seq-*") if p.is_dir())
        if not sequences:
            raise DgclocError("no seq-XX sequence folders here", scene_dir)
    frames, skipped = read_frames(scene_dir, list_frames(scene_dir, sequences), calibration)
    if skipped:
        raise DgclocError("pose is not finite", frame_file(scene_dir, skipped[0], "pose"))
    return frames


def resolve_names(names: Iterable[str], on_disk: Iterable[str], source: Path) -> dict[str, str]:
    """Map names of a pair/list file to on-disk names by frame id (.png in the file, .jpg
    on disk and vice versa)."""
    by_key = {frame_key(n): n for n in on_disk}
    out = {}
    for name in names:
        key = frame_key(name)
        if key not in by_key:
            raise DgclocError(f"{name!r} is not a frame of the scene", source)
        out[name] = by_key[key]
    return out


def read_densevlad_pairs(path: Path, on_disk: Iterable[str]) -> dict[str, list[str]]:
    """A DenseVLAD ``<scene>_top10.txt`` with its names mapped to the frames on disk."""
    raw = read_pairs(path)
    mapping = resolve_names({n for q, dbs in raw.items() for n in (q, *dbs)}, on_disk, path)
    return {mapping[q]: [mapping[d] for d in dbs] for q, dbs in raw.items()}


def _default_pairs(root: Path, scene: str) -> list[Path]:
    """hloc's layout first, then GoMatch's (``data/7scenes/<scene>/<scene>_top10.txt``)."""
    return [Path(root) / PAIRS_DIR / f"{scene}_top10.txt",
            Path(root) / scene / f"{scene}_top10.txt"]


def _pair_file(root: Path, scene: str, pairs_path: Path | None | Default) -> Path | None:
    return pair_file(pairs_path, _default_pairs(root, scene))


def prepare_depth(
    root: Path,
    scene: str,
    pairs_path: Path | None | Default = "default",
    calibration: RGBDCalibration = GOMATCH_7SCENES,
    progress: bool = False,
) -> Scene:
    """GoMatch's depth route. With a pair file its queries and db frames are used (as
    ``process_scenes_retrieval`` does); otherwise the test and train splits, and
    ``pairs=None`` (the pipeline retrieves)."""
    scene_dir = Path(root) / scene
    if not scene_dir.is_dir():
        raise DgclocError(f"7Scenes scene folder {scene!r} not found", root)
    train = list_frames(scene_dir, read_split(scene_dir / "TrainSplit.txt"))
    test = list_frames(scene_dir, read_split(scene_dir / "TestSplit.txt"))
    notes = []
    pair_file = _pair_file(root, scene, pairs_path)
    pairs = None
    if pair_file is not None:
        pairs = read_densevlad_pairs(pair_file, train + test)
        query_names = sorted(pairs)
        db_names = sorted({d for dbs in pairs.values() for d in dbs})
        notes.append(f"queries and db frames from {pair_file}")
        leaked = sorted(set(query_names) & set(train))
        if leaked:
            notes.append(f"warning: {len(leaked)} queries are train-split frames "
                         f"(e.g. {leaked[0]})")
    else:
        query_names, db_names = test, train
        notes.append("no DenseVLAD pair file: pairs=None (the pipeline retrieves)")

    gt, skipped = {}, []
    for name in query_names:
        pose = read_pose(frame_file(scene_dir, name, "pose"))
        if pose is None:
            skipped.append(name)
        else:
            gt[name] = pose
    frames, skipped_db = read_frames(scene_dir, db_names, calibration)
    skipped += skipped_db
    if skipped:
        notes.append(f"{len(skipped)} frames skipped for a non-finite pose.txt "
                     f"(e.g. {skipped[0]})")
    if not gt:
        raise DgclocError("no query frame with a valid pose", scene_dir)
    if pairs is not None:
        pairs = {q: [d for d in dbs if d not in skipped] for q, dbs in pairs.items() if q in gt}
    camera = calibration.color_camera()
    return benchmark_scene("7scenes", scene, "depth", scene_dir, {name: camera for name in gt},
                           gt, [f.name for f in frames], pairs,
                           map_builder=partial(_build, frames=frames, progress=progress),
                           name_style=NAME_STYLE, notes=notes)


TRIANGULATED_NOTE = "TRIANGULATED_BY_DGCLOC.txt"


def triangulate_scene(
    root: Path, scene: str, output: Path | None = None, num_threads: int = 1,
    progress: bool = False,
) -> Path:
    """A Sattler-layout SfM model of all train + test frames, triangulated from ``pose.txt``.

    Sattler's models were triangulated with COLMAP SIFT from the 7Scenes poses too, but from
    his own reconstruction setup: numbers on this model are dgcloc's, not comparable to hloc's
    published ones. Writes ``<output>/{cameras,images,points3D}.bin`` and ``list_test.txt``
    (default ``<root>/7scenes_sfm_triangulated/<scene>/triangulated``) and a note saying so.
    """
    from ..sfm import triangulate

    scene_dir = Path(root) / scene
    if not scene_dir.is_dir():
        raise DgclocError(f"7Scenes scene folder {scene!r} not found", root)
    train = list_frames(scene_dir, read_split(scene_dir / "TrainSplit.txt"))
    test = list_frames(scene_dir, read_split(scene_dir / "TestSplit.txt"))
    poses = {n: read_pose(frame_file(scene_dir, n, "pose")) for n in train + test}
    valid = {n: p for n, p in poses.items() if p is not None}
    camera = CENTRED_7SCENES.color_camera()  # Sattler's models: PINHOLE 525 525 320 240
    output = Path(output) if output is not None else Path(root) / SFM_DIR / scene / "triangulated"
    model = triangulate(scene_dir, {n: camera for n in valid}, valid, output, num_threads,
                        progress)
    test_names = [n for n in test if n in valid]
    write_text_atomic(output / "list_test.txt", "".join(f"{n}\n" for n in test_names))
    write_text_atomic(
        output / TRIANGULATED_NOTE,
        f"Triangulated by dgcloc (COLMAP SIFT, poses from pose.txt held fixed): "
        f"{model.num_reg_images()} images, {model.num_points3D()} points, "
        f"{len(poses) - len(valid)} frames skipped for a non-finite pose.\n"
        "Not Sattler's 7scenes_sfm_triangulated model: results are not comparable to "
        "hloc's published 7Scenes numbers.\n",
    )
    return output


def _build(feature_path: Path, frames: list[RGBDFrame], progress: bool):
    return build_depth_map(frames, feature_path, progress=progress)


def read_test_list(path: Path) -> list[str]:
    """``list_test.txt``: one image name per line."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("test list not found", path)
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise DgclocError("test list is empty", path)
    bad = [n for n in names if len(n.split()) != 1]
    if bad:
        raise DgclocError(f"expected one image name per line, got {bad[0]!r}", path)
    return names


def prepare_sfm(
    root: Path,
    scene: str,
    workdir: Path,
    sfm_dir: Path | None = None,
    test_list: Path | None = None,
    pairs_path: Path | None | Default = "default",
) -> Scene:
    """hloc's 7Scenes route: the reference model (SIFT model minus the test images) is
    written to ``<workdir>/reference_sfm``."""
    scene_dir = Path(root) / scene
    sfm_dir = Path(sfm_dir) if sfm_dir is not None else Path(root) / SFM_DIR / scene / \
        "triangulated"
    test_list = Path(test_list) if test_list is not None else sfm_dir / "list_test.txt"
    full = ModelArrays.read(sfm_dir, require_points=True)
    test = read_test_list(test_list)
    in_model = set(full.image_names)
    missing = [n for n in test if n not in in_model]
    if missing:
        raise DgclocError(f"{len(missing)} test images are not in the model "
                          f"{sfm_dir} (e.g. {missing[0]!r})", test_list)
    if not scene_dir.is_dir():
        raise DgclocError(f"7Scenes scene folder {scene!r} (the images) not found", root)
    on_disk = {p.relative_to(scene_dir).as_posix() for p in scene_dir.glob("seq-*/frame-*")}
    absent = [n for n in full.image_names if n not in on_disk]
    if absent:
        raise DgclocError(f"{len(absent)} model images are missing under {scene_dir} "
                          f"(e.g. {absent[0]!r})")
    reference = full.without_images(test, min_views=1)
    sfm = reference.write(Path(workdir) / "reference_sfm")
    cameras, poses = full.image_cameras(), full.poses()
    queries: dict[str, Camera] = {n: cameras[n] for n in test}
    notes = [f"reference model: {reference.num_images} db images, "
             f"{len(reference.point_ids)} points (of {len(full.point_ids)})"]
    if (sfm_dir / TRIANGULATED_NOTE).is_file():
        notes.append(f"model triangulated by dgcloc, not Sattler's ({sfm_dir / TRIANGULATED_NOTE})")
    pair_file = _pair_file(root, scene, pairs_path)
    pairs = None
    if pair_file is not None:
        pairs = read_pairs(pair_file)
        no_pairs = [q for q in test if q not in pairs]
        if no_pairs:
            raise DgclocError(f"{len(no_pairs)} test images have no pairs "
                              f"(e.g. {no_pairs[0]!r})", pair_file)
        pairs = {q: pairs[q] for q in test}
    else:
        notes.append("no DenseVLAD pair file: pairs=None (not hloc's protocol; the pipeline "
                     "retrieves with VLAD)")
    return benchmark_scene("7scenes", scene, "sfm", scene_dir, queries,
                           {n: poses[n] for n in test}, list(reference.image_names), pairs,
                           sfm=sfm, name_style=NAME_STYLE, notes=notes)
