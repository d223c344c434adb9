"""Cambridge Landmarks: hloc's SfM route with Sattler's 1024-px models.

Raw layout (``<root>/<Scene>/``): ``seqN/frameXXXXX.png`` (1920×1080), ``dataset_train.txt``
/ ``dataset_test.txt`` (PoseNet: 3 header lines, then ``ImageFile X Y Z W P Q R`` = camera
centre and the w,x,y,z quaternion of the world→camera rotation, so t = −R·c) and
``reconstruction.nvm`` (VisualSFM). Sattler's re-triangulated models sit in
``<root>/CambridgeLandmarks_Colmap_Retriangulated_1024px/<Scene>/`` as ``model_train``
(db images with points), ``empty_all`` (text model of every image, no points) and
``list_query.txt``.

hloc's protocol: the db model is ``model_train`` **rescaled to the full images** (f, cx, cy
× w_orig/w_model; SIMPLE_RADIAL k unchanged; here the 2D observations are rescaled too,
where hloc leaves them); queries are ``list_query.txt`` with ``empty_all``'s cameras rescaled
the same way; ground truth is ``empty_all``'s poses, not the PoseNet files (hloc#249);
retrieval is NetVLAD top-10 (``pairs-query-netvlad10.txt``, from hloc or PixLoc's release).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..io.text import pair_file, read_pairs
from ..scene import Scene
from .base import benchmark_scene
from .model_arrays import ModelArrays, image_size, scale_camera
from .nvm import nvm_to_model, read_nvm

SCENES = ("KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "GreatCourt")
# GoMatch / DGC-GNN evaluate these four (split keys kings, old, shop, stmarys).
GOMATCH_SCENES = ("KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch")
ALIASES = {"kings": "KingsCollege", "old": "OldHospital", "shop": "ShopFacade",
           "stmarys": "StMarysChurch"}
SATTLER_DIR = "CambridgeLandmarks_Colmap_Retriangulated_1024px"
PAIRS_NAME = "pairs-query-netvlad10.txt"
NAME_STYLE = "seqN/frameXXXXX.png, relative to <root>/<Scene>"
POSENET_HEADER_LINES = 3

Default = Literal["default"]


def read_posenet_poses(path: Path) -> dict[str, Rigid3d]:
    """PoseNet ``dataset_{train,test}.txt``: ``cam_from_world`` per image (t = −R·c)."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("PoseNet pose file not found", path)
    lines = path.read_text().splitlines()
    if len(lines) < POSENET_HEADER_LINES:
        raise DgclocError("expected 3 header lines", path)
    poses = {}
    for number, line in enumerate(lines[POSENET_HEADER_LINES:], POSENET_HEADER_LINES + 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 8:
            raise DgclocError(f"line {number}: expected 'ImageFile X Y Z W P Q R'", path)
        try:
            values = np.array(tokens[1:], dtype=np.float64)
        except ValueError:
            raise DgclocError(f"line {number}: non-numeric pose", path) from None
        if not np.all(np.isfinite(values)) or np.linalg.norm(values[3:]) < 1e-12:
            raise DgclocError(f"line {number}: invalid pose", path)
        rotation = Rigid3d.from_quat_wxyz(values[3:], np.zeros(3)).rotation
        poses[tokens[0]] = Rigid3d(rotation, -rotation @ values[:3])
    if not poses:
        raise DgclocError("no poses listed", path)
    return poses


def read_image_list(path: Path) -> list[str]:
    """``list_query.txt``: one image name per line (extra columns ignored, as hloc)."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("image list not found", path)
    names = [line.split()[0] for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise DgclocError("image list is empty", path)
    return names


def full_sizes(model: ModelArrays, image_dir: Path,
               size: tuple[int, int] | None = None) -> dict[int, tuple[int, int]]:
    """Full-resolution size per camera id: ``size`` or the header of its first image."""
    sizes = {}
    for i, cid in enumerate(model.image_camera_ids.tolist()):
        if cid not in sizes:
            sizes[cid] = tuple(size) if size else image_size(
                Path(image_dir) / model.image_names[i])
    for cid, (w, h) in sizes.items():
        cam = model.cameras[cid]
        sx, sy = w / cam.width, h / cam.height
        if abs(sx - sy) > 0.01 * sx:
            raise DgclocError(f"camera {cid} is {cam.width}x{cam.height} in the model but its "
                              f"images are {w}x{h}: not a uniform rescale")
    return sizes


def query_cameras(model: ModelArrays, names: Iterable[str], image_dir: Path,
                  size: tuple[int, int] | None = None) -> dict[str, Camera]:
    """Cameras of ``names`` in ``model`` rescaled to their images' full size."""
    cameras = model.image_cameras()
    out = {}
    for name in names:
        if name not in cameras:
            raise DgclocError(f"query {name!r} is not in the model")
        w, h = size if size else image_size(Path(image_dir) / name)
        out[name] = scale_camera(cameras[name], w, h)
    return out


def _pair_file(root: Path, scene: str, pairs_path: Path | None | Default) -> Path | None:
    return pair_file(pairs_path, [Path(root) / scene / PAIRS_NAME,
                                  Path(root) / SATTLER_DIR / scene / PAIRS_NAME])


def prepare_sfm(
    root: Path,
    scene: str,
    workdir: Path,
    sattler_dir: Path | None = None,
    pairs_path: Path | None | Default = "default",
    gt: Literal["sattler", "posenet"] = "sattler",
    reference: Literal["sattler", "nvm"] = "sattler",
    size: tuple[int, int] | None = None,
) -> Scene:
    """hloc's Cambridge route. The rescaled db model goes to ``<workdir>/model_train_fullres``.

    ``gt="posenet"`` takes the ground truth from ``dataset_test.txt`` instead (GoMatch's
    choice); ``reference="nvm"`` builds the db model from ``reconstruction.nvm`` minus the
    queries instead of ``model_train``. ``size`` skips reading image headers (1920×1080).
    """
    scene_dir = Path(root) / scene
    if not scene_dir.is_dir():
        raise DgclocError(f"Cambridge scene folder {scene!r} not found", root)
    sattler = Path(sattler_dir) if sattler_dir is not None else Path(root) / SATTLER_DIR / scene
    train = ModelArrays.read(sattler / "model_train", require_points=True) \
        if reference == "sattler" else None
    query_names = read_image_list(sattler / "list_query.txt")
    every = ModelArrays.read(sattler / "empty_all")
    queries = query_cameras(every, query_names, scene_dir, size)
    notes = []
    if gt == "sattler":
        poses = every.poses()
        gt_poses = {n: poses[n] for n in query_names}
    elif gt == "posenet":
        posenet = read_posenet_poses(scene_dir / "dataset_test.txt")
        missing = [n for n in query_names if n not in posenet]
        if missing:
            raise DgclocError(f"{len(missing)} queries have no PoseNet pose "
                              f"(e.g. {missing[0]!r})", scene_dir / "dataset_test.txt")
        gt_poses = {n: posenet[n] for n in query_names}
        notes.append("ground truth: PoseNet dataset_test.txt (not hloc's protocol)")
    else:
        raise DgclocError(f"unknown gt {gt!r} (sattler or posenet)")
    out = Path(workdir) / "model_train_fullres"
    if train is not None:
        model = train.rescaled(full_sizes(train, scene_dir, size))
    elif reference == "nvm":
        nvm_path = scene_dir / "reconstruction.nvm"
        models = read_nvm(nvm_path)
        nvm = models[int(np.argmax([len(m.names) for m in models]))]
        model = nvm_to_model(nvm, image_dir=scene_dir)
        model = model.without_images([n for n in query_names if n in model.image_names])
        notes.append(f"db model from {nvm_path} minus the queries")
    else:
        raise DgclocError(f"unknown reference {reference!r} (sattler or nvm)")
    leaked = sorted(set(model.image_names) & set(query_names))
    if leaked:
        raise DgclocError(f"{len(leaked)} queries are db images of the model "
                          f"(e.g. {leaked[0]!r})")
    sfm = model.write(out)
    pair_file = _pair_file(root, scene, pairs_path)
    pairs = None
    if pair_file is not None:
        raw = read_pairs(pair_file)
        no_pairs = [q for q in query_names if q not in raw]
        if no_pairs:
            raise DgclocError(f"{len(no_pairs)} queries have no pairs (e.g. {no_pairs[0]!r})",
                              pair_file)
        pairs = {q: raw[q] for q in query_names}
    else:
        notes.append(f"no {PAIRS_NAME}: pairs=None (the pipeline retrieves with VLAD)")
    return benchmark_scene("cambridge", scene, "sfm", scene_dir, queries, gt_poses,
                           list(model.image_names), pairs, sfm=sfm, name_style=NAME_STYLE,
                           notes=notes)
