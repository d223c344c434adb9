"""The protocols of the benchmark routes and :func:`benchmark_scene`, the :class:`Scene`
every adapter (:mod:`.sevenscenes`, :mod:`.cambridge`) produces.

The adapters and the package's registry import these from here, never from the package
itself, so no module of the package imports the ``__init__`` that imports it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from ..geometry import Camera, Rigid3d
from ..io.colmap import read_model
from ..provenance import fingerprint
from ..scene import Protocol, Route, Scene
from ..scene_map import MAP_VERSION, SceneMap, map_of_model, model_digest

# hloc's evaluate() (pipelines/Cambridge/utils.py), shared by 7Scenes and Cambridge.
HLOC_THRESHOLDS = ((0.01, 1.0), (0.02, 2.0), (0.03, 3.0), (0.05, 5.0), (0.25, 2.0),
                   (0.5, 5.0), (5.0, 10.0))
# The recall lines the DGC-GNN / GoMatch evaluation prints (spec/dgcgnn.md §4.2).
GOMATCH_THRESHOLDS = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0), (1.0, 10.0))


# The protocol of each benchmark route, keyed (dataset, route).
BENCHMARK_PROTOCOLS: dict[tuple[str, str], Protocol] = {
    ("7scenes", "sfm"): Protocol(
        name="hloc 7Scenes",
        retrieval="DenseVLAD top-10 (7scenes_densevlad_retrieval_top_10/<scene>_top10.txt)",
        gt="poses of Sattler's triangulated SIFT model (7scenes_sfm_triangulated)",
        thresholds=HLOC_THRESHOLDS,
        pnp="hloc",
        detector="SuperPoint 4096, r1024 (hloc)",
        notes="reference = SIFT model minus list_test.txt; hloc localizes at 12 px, "
              "no covisibility clustering",
    ),
    ("7scenes", "depth"): Protocol(
        name="GoMatch / DGC-GNN 7Scenes",
        retrieval="DenseVLAD top-10 (<scene>_top10.txt); without it dgcloc's VLAD",
        gt="7Scenes pose.txt (camera→world, inverted)",
        thresholds=GOMATCH_THRESHOLDS,
        pnp="dgcgnn",
        detector="SIFT-1024 ([DGC] §Visual Localization; the GoMatch README uses SuperPoint)",
        notes="3D points from raw Kinect depth at each db frame's keypoints, one frame per "
              "point; gravity alignment skipped (it rotates the world only)",
    ),
    ("cambridge", "sfm"): Protocol(
        name="hloc Cambridge",
        retrieval="NetVLAD top-10 (pairs-query-netvlad10.txt); without it dgcloc's VLAD",
        gt="poses of Sattler's empty_all model (not the PoseNet txt, hloc#249)",
        thresholds=HLOC_THRESHOLDS,
        pnp="hloc",
        detector="SuperPoint (hloc 4096 r1024; DGC-GNN 1024 at full resolution); the "
                 "learned stand-in here is --detector xfeat",
        notes="model_train rescaled from 1024 px to the full images; GoMatch/DGC-GNN "
              "evaluate without GreatCourt",
    ),
}


def benchmark_scene(
    dataset: str,
    name: str,
    route: Route,
    images: Path,
    queries: Mapping[str, Camera],
    gt: Mapping[str, Rigid3d],
    db_names: Sequence[str],
    pairs: dict[str, list[str]] | None,
    *,
    sfm: Path | None = None,
    map_builder: Callable[[Path], SceneMap] | None = None,
    name_style: str = "",
    notes: Sequence[str] = (),
) -> Scene:
    """One dataset scene under its route's protocol. The map comes from exactly one of
    ``sfm`` (a COLMAP model of the db images: its points tied to the run's keypoints, the
    model re-triangulated on learned ones) and ``map_builder`` (features.h5 → map, the depth
    route's 3D points at any detector's keypoints)."""
    if (sfm is None) == (map_builder is None):
        raise ValueError("a benchmark scene needs exactly one of sfm and map_builder")
    protocol = BENCHMARK_PROTOCOLS[(dataset, route)]
    settings = {"dataset": dataset, "scene": name, "route": route,
                "images": Path(images).resolve().as_posix(),
                "db_images": fingerprint(names=sorted(db_names)), "map_version": MAP_VERSION}
    if sfm is not None:
        settings["model"] = model_digest(sfm)

        def map_builder(feature_path: Path) -> SceneMap:
            feature_path = Path(feature_path)
            return map_of_model(read_model(sfm), feature_path, (), feature_path.parent,
                                progress=False)

    protocol_notes = [protocol.notes] if protocol.notes else []
    return Scene(
        images=Path(images), db_names=list(db_names), queries=dict(queries),
        build_map=map_builder, map_settings=settings, gt=dict(gt), pairs=pairs,
        thresholds=tuple(protocol.thresholds),
        notes=[f"protocol: {protocol.name}", *protocol_notes, *notes],
        sfm=None if sfm is None else Path(sfm), units="m", dataset=dataset, name=name,
        route=route, protocol=protocol, name_style=name_style)
