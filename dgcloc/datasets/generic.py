"""A dataset scene written as the generic inputs of ``dgcloc localize``.

:func:`write_generic_scene` turns a dataset's :class:`~dgcloc.scene.Scene` into the hloc text
files the command line reads, so every route of every adapter can also be run as a generic
scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import DgclocError
from ..io.atomic import write_text_atomic
from ..io.text import write_pairs, write_poses, write_query_list
from ..layout import TOPK
from ..scene import Scene
from .rgbd import scene_map_to_model


@dataclass(frozen=True)
class GenericScene:
    """The files of :func:`write_generic_scene` and the command that runs them."""

    images: Path
    sfm: Path
    queries: Path
    gt: Path
    pairs: Path | None
    command: str


def write_generic_scene(
    scene: Scene, outdir: Path, feature_path: Path | None = None
) -> GenericScene:
    """Write ``queries.txt``, ``gt_poses.txt``, ``pairs.txt`` (hloc formats) and, for the
    depth route, ``model/`` (the depth points as a COLMAP model, which needs the
    ``feature_path`` the map is built on), plus ``command.txt`` with the ``dgcloc localize``
    line that runs the scene through the generic pipeline."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    queries, gt = outdir / "queries.txt", outdir / "gt_poses.txt"
    write_query_list(queries, scene.queries)
    write_poses(gt, scene.gt)
    pairs = None
    if scene.pairs is not None:
        pairs = outdir / "pairs.txt"
        write_pairs(pairs, scene.pairs)
    if scene.sfm is not None:
        sfm = scene.sfm
    else:
        if feature_path is None:
            raise DgclocError("the depth route's model needs feature_path (the features.h5 "
                              "of the db frames)")
        # Rebuilt on exactly these keypoints, so the model and the file agree.
        smap = scene.build_map(feature_path)
        sfm = scene_map_to_model(smap, Path(feature_path)).write(outdir / "model")
    command = " ".join([
        "dgcloc localize", f"--images {scene.images}", f"--sfm {sfm}",
        f"--queries {queries}", *([f"--pairs {pairs}"] if pairs else []), f"--gt {gt}",
        f"--topk {scene.protocol.topk if scene.protocol else TOPK}", f"--units {scene.units}",
        f"--workdir {outdir / 'run'}",
    ])
    write_text_atomic(outdir / "command.txt", command + "\n")
    return GenericScene(Path(scene.images), Path(sfm), queries, gt, pairs, command)
