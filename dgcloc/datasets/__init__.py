"""Benchmark datasets (7Scenes, Cambridge Landmarks) turned into dgcloc inputs.

Every adapter returns a :class:`SceneInputs`: the image root, the query cameras and their
ground-truth poses, the database images, the retrieval pairs of the protocol and either a
COLMAP model of the database images (SfM route, for ``pipeline.run``) or a builder of the
descriptor-free map straight from depth (depth route). :func:`write_generic_scene` writes
them as the hloc text files that ``dgcloc localize`` reads, so every route can also be run
from the command line. Where the data come from: :mod:`dgcloc.datasets.check` and
``docs/datasets.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..io.atomic import write_text_atomic
from ..io.text import write_pairs, write_poses, write_query_list
from ..scene_map import SceneMap, build_map, read_model

Route = Literal["sfm", "depth"]

# hloc's evaluate() (pipelines/Cambridge/utils.py), shared by 7Scenes and Cambridge.
HLOC_THRESHOLDS = ((0.01, 1.0), (0.02, 2.0), (0.03, 3.0), (0.05, 5.0), (0.25, 2.0),
                   (0.5, 5.0), (5.0, 10.0))
# The recall lines the DGC-GNN / GoMatch evaluation prints (spec/dgcgnn.md §4.2).
GOMATCH_THRESHOLDS = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0), (1.0, 10.0))


@dataclass(frozen=True)
class Protocol:
    """The benchmark settings a number was produced with, so reports can state them."""

    name: str
    retrieval: str
    gt: str
    topk: int = 10
    merge: str = "after"  # merge after match: each retrieved db image matched separately
    pnp: str = "hloc"  # preset in dgcloc.localize.confs
    thresholds: tuple[tuple[float, float], ...] = HLOC_THRESHOLDS
    detector: str = "SIFT, 1024 keypoints (dgcloc extract)"
    notes: str = ""


PROTOCOLS: dict[tuple[str, str], Protocol] = {
    ("7scenes", "sfm"): Protocol(
        name="hloc 7Scenes",
        retrieval="DenseVLAD top-10 (7scenes_densevlad_retrieval_top_10/<scene>_top10.txt)",
        gt="poses of Sattler's triangulated SIFT model (7scenes_sfm_triangulated)",
        pnp="hloc",
        notes="reference = SIFT model minus list_test.txt; hloc localizes at 12 px, "
              "no covisibility clustering",
    ),
    ("7scenes", "depth"): Protocol(
        name="GoMatch / DGC-GNN 7Scenes",
        retrieval="DenseVLAD top-10 (<scene>_top10.txt); without it dgcloc's VLAD",
        gt="7Scenes pose.txt (camera→world, inverted)",
        pnp="dgcgnn",
        thresholds=GOMATCH_THRESHOLDS,
        detector="SIFT-1024 ([DGC] §Visual Localization; the GoMatch README uses SuperPoint)",
        notes="3D points from raw Kinect depth at each db frame's keypoints, one frame per "
              "point; gravity alignment skipped (it rotates the world only)",
    ),
    ("cambridge", "sfm"): Protocol(
        name="hloc Cambridge",
        retrieval="NetVLAD top-10 (pairs-query-netvlad10.txt); without it dgcloc's VLAD",
        gt="poses of Sattler's empty_all model (not the PoseNet txt, hloc#249)",
        pnp="hloc",
        notes="model_train rescaled from 1024 px to the full images; GoMatch/DGC-GNN "
              "evaluate without GreatCourt",
    ),
}


@dataclass
class SceneInputs:
    """Everything a localization run of one benchmark scene needs.

    Names are relative to ``images``. ``gt`` holds ``cam_from_world`` of the queries. Exactly
    one of ``sfm`` (a COLMAP model of the db images) and ``map_builder`` (features.h5 →
    SceneMap, the depth route) is set.
    """

    dataset: str
    scene: str
    route: Route
    images: Path
    queries: dict[str, Camera]
    gt: dict[str, Rigid3d]
    db_names: list[str]
    pairs: dict[str, list[str]] | None
    protocol: Protocol
    sfm: Path | None = None
    map_builder: Callable[[Path], SceneMap] | None = None
    scene_map: SceneMap | None = None
    units: str = "m"
    name_style: str = ""
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        if (self.sfm is None) == (self.map_builder is None):
            raise ValueError("SceneInputs needs exactly one of sfm and map_builder")

    @property
    def image_names(self) -> list[str]:
        """Every image to extract features for: db images and queries."""
        return sorted(set(self.db_names) | set(self.queries))

    def build_map(self, feature_path: Path | None = None, progress: bool = False) -> SceneMap:
        """The descriptor-free map on ``feature_path``'s keypoints (cached per instance)."""
        if feature_path is None:
            if self.scene_map is None:
                raise DgclocError("building the map needs the features.h5 of the db images")
            return self.scene_map
        if self.map_builder is not None:
            self.scene_map = self.map_builder(Path(feature_path))
        else:
            self.scene_map = build_map(read_model(self.sfm), Path(feature_path),
                                       progress=progress)
        return self.scene_map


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
    inputs: SceneInputs, outdir: Path, feature_path: Path | None = None
) -> GenericScene:
    """Write ``queries.txt``, ``gt_poses.txt``, ``pairs.txt`` (hloc formats) and, for the
    depth route, ``model/`` (the depth points as a COLMAP model, which needs the
    ``feature_path`` the map is built on), plus ``command.txt`` with the ``dgcloc localize``
    line that runs the scene through the generic pipeline."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    queries, gt = outdir / "queries.txt", outdir / "gt_poses.txt"
    write_query_list(queries, inputs.queries)
    write_poses(gt, inputs.gt)
    pairs = None
    if inputs.pairs is not None:
        pairs = outdir / "pairs.txt"
        write_pairs(pairs, inputs.pairs)
    if inputs.sfm is not None:
        sfm = inputs.sfm
    else:
        from .rgbd import scene_map_to_model

        if feature_path is None:
            raise DgclocError("the depth route's model needs feature_path (the features.h5 "
                              "of the db frames)")
        # Rebuilt on exactly these keypoints, so the model and the file agree.
        smap = inputs.build_map(feature_path)
        sfm = scene_map_to_model(smap, Path(feature_path)).write(outdir / "model")
    command = " ".join([
        "dgcloc localize", f"--images {inputs.images}", f"--sfm {sfm}",
        f"--queries {queries}", *([f"--pairs {pairs}"] if pairs else []), f"--gt {gt}",
        f"--topk {inputs.protocol.topk}", f"--units {inputs.units}",
        f"--workdir {outdir / 'run'}",
    ])
    write_text_atomic(outdir / "command.txt", command + "\n")
    return GenericScene(Path(inputs.images), Path(sfm), queries, gt, pairs, command)


from . import cambridge, sevenscenes  # noqa: E402  (they build the types above)


@dataclass(frozen=True)
class DatasetInfo:
    """A benchmark: its scenes, the subset GoMatch/DGC-GNN evaluate, its routes."""

    name: str
    scenes: tuple[str, ...]
    evaluated_scenes: tuple[str, ...]
    routes: tuple[str, ...]
    aliases: dict[str, str]
    units: str = "m"

    def scene(self, name: str) -> str:
        """Canonical scene name (case-insensitive; GoMatch split keys accepted)."""
        lowered = {s.lower(): s for s in self.scenes}
        key = self.aliases.get(name.lower(), name.lower())
        if key.lower() not in lowered:
            raise DgclocError(f"unknown {self.name} scene {name!r}; scenes: "
                              f"{', '.join(self.scenes)}")
        return lowered[key.lower()]


DATASETS: dict[str, DatasetInfo] = {
    "7scenes": DatasetInfo("7scenes", sevenscenes.SCENES, sevenscenes.SCENES,
                           ("sfm", "depth"), {}),
    "cambridge": DatasetInfo("cambridge", cambridge.SCENES, cambridge.GOMATCH_SCENES,
                             ("sfm",), cambridge.ALIASES),
}


def prepare_scene(
    dataset: str,
    scene: str,
    root: Path,
    workdir: Path,
    route: Route = "sfm",
    feature_path: Path | None = None,
    **options,
) -> SceneInputs:
    """The :class:`SceneInputs` of one scene; ``options`` go to the adapter (paths of the
    model, pairs and lists; ``calibration`` for the depth route; ``gt``, ``reference`` and
    ``size`` for Cambridge). With ``feature_path`` the map is built on it as well."""
    if dataset not in DATASETS:
        raise DgclocError(f"unknown dataset {dataset!r}; datasets: {', '.join(DATASETS)}")
    info = DATASETS[dataset]
    if route not in info.routes:
        raise DgclocError(f"{dataset} has no {route!r} route; routes: {', '.join(info.routes)}")
    scene = info.scene(scene)
    if dataset == "7scenes" and route == "depth":
        return sevenscenes.prepare_depth(root, scene, feature_path=feature_path, **options)
    if dataset == "7scenes":
        inputs = sevenscenes.prepare_sfm(root, scene, workdir, **options)
    else:
        inputs = cambridge.prepare_sfm(root, scene, workdir, **options)
    if feature_path is not None:
        inputs.build_map(feature_path)
    return inputs


__all__ = [
    "DATASETS", "GOMATCH_THRESHOLDS", "HLOC_THRESHOLDS", "PROTOCOLS", "DatasetInfo",
    "GenericScene", "Protocol", "SceneInputs", "prepare_scene", "write_generic_scene",
]
