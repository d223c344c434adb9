"""What every benchmark adapter produces: :class:`SceneInputs` and its :class:`Protocol`.

The adapters (:mod:`.sevenscenes`, :mod:`.cambridge`) and the package's registry import these
types from here, never from the package itself, so no module of the package imports the
``__init__`` that imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..io.colmap import read_model
from ..layout import TOPK
from ..scene_map import SceneMap, map_of_model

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
    topk: int = TOPK
    merge: str = "after"  # merge after match: each retrieved db image matched separately
    pnp: str = "hloc"  # preset in dgcloc.localize.confs
    thresholds: tuple[tuple[float, float], ...] = HLOC_THRESHOLDS
    # the keypoints of the protocol's published numbers (reports name the run's own beside it)
    detector: str = "SIFT"
    notes: str = ""


# The protocol of each benchmark route, keyed (dataset, route).
BENCHMARK_PROTOCOLS: dict[tuple[str, str], Protocol] = {
    ("7scenes", "sfm"): Protocol(
        name="hloc 7Scenes",
        retrieval="DenseVLAD top-10 (7scenes_densevlad_retrieval_top_10/<scene>_top10.txt)",
        gt="poses of Sattler's triangulated SIFT model (7scenes_sfm_triangulated)",
        pnp="hloc",
        detector="SuperPoint 4096, r1024 (hloc)",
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
        detector="SuperPoint (hloc 4096 r1024; DGC-GNN 1024 at full resolution); the "
                 "learned stand-in here is --detector xfeat",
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
        feature_path = Path(feature_path)
        if self.map_builder is not None:  # depth route: 3D points at any detector's keypoints
            self.scene_map = self.map_builder(feature_path)
        else:  # learned keypoints re-triangulate the model beside the features file
            self.scene_map = map_of_model(read_model(self.sfm), feature_path, (),
                                          feature_path.parent, progress=progress)
        return self.scene_map
