"""What one run localizes: :class:`Scene`, and the :class:`Protocol` a benchmark's numbers follow.

Every producer makes a :class:`Scene`: a generic COLMAP scene (:func:`scene_of_model`, the
whole run and the demo), a dataset adapter (:mod:`dgcloc.datasets`, 7Scenes and Cambridge
under their protocols) and the localization benchmark's folds (:mod:`dgcloc.benchmark`). The
run engine (:mod:`dgcloc.pipeline`) takes nothing else.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pycolmap

from . import scene_map
from .evaluation import DEFAULT_THRESHOLDS
from .geometry import Camera, Rigid3d
from .io.colmap import read_model
from .layout import TOPK
from .scene_map import SceneMap

Route = Literal["sfm", "depth"]


@dataclass(frozen=True)
class Protocol:
    """The benchmark settings a number was produced with, so reports can state them."""

    name: str
    retrieval: str
    gt: str
    thresholds: tuple[tuple[float, float], ...]  # (translation, degrees) of its recall lines
    topk: int = TOPK
    merge: str = "after"  # merge after match: each retrieved db image matched separately
    pnp: str = "hloc"  # preset in dgcloc.pnp.confs
    # the keypoints of the protocol's published numbers (reports name the run's own beside it)
    detector: str = "SIFT"
    notes: str = ""


@dataclass
class Scene:
    """Images, db images, queries, and how the map is built.

    ``map_settings`` is everything the map depends on besides the features (the model's
    content, the held-out images, the dataset route, ...): with the features' fingerprint it
    is the map's provenance, which decides whether an existing ``map.h5`` is reused. A
    dataset's scene also names itself (``dataset``, ``name``, ``route``) and its ``protocol``.
    """

    images: Path
    db_names: list[str]
    queries: dict[str, Camera]
    build_map: Callable[[Path], SceneMap]  # features.h5 -> SceneMap (not yet saved)
    map_settings: dict
    gt: dict[str, Rigid3d] = field(default_factory=dict)  # cam_from_world of the queries
    pairs: dict[str, list[str]] | None = None  # given retrieval; None: the run retrieves
    thresholds: tuple = DEFAULT_THRESHOLDS
    notes: list[str] = field(default_factory=list)
    sfm: Path | None = None  # the database images' COLMAP model, when the map comes from one
    holdout: list[str] = field(default_factory=list)  # images of ``sfm`` that are queries
    units: str = "scene units"
    dataset: str = ""
    name: str = ""
    route: Route = "sfm"
    protocol: Protocol | None = None
    name_style: str = ""  # how the dataset names its images, for error messages

    @property
    def image_names(self) -> list[str]:
        """Every image to extract features for: db images and queries."""
        return sorted(set(self.db_names) | set(self.queries))


def scene_of_model(
    images: Path,
    sfm: Path,
    queries: Mapping[str, Camera],
    gt: Mapping[str, Rigid3d] | None = None,
    holdout: Sequence[str] = (),
    model: pycolmap.Reconstruction | None = None,
    progress: bool = True,
) -> Scene:
    """The scene of a COLMAP model's registered images but ``holdout``: its map is the
    model's points tied to the run's keypoints (re-triangulated on learned ones)."""
    model = model if model is not None else read_model(sfm)
    holdout = list(holdout)
    db_names = sorted(im.name for im in model.images.values() if im.has_pose)
    db_names = [n for n in db_names if n not in set(holdout)]

    def build(feature_path: Path) -> SceneMap:
        smap = scene_map.map_of_model(model, feature_path, holdout, Path(feature_path).parent,
                                      progress)
        scene_map.check_not_empty(smap, sfm, holdout)
        return smap

    return Scene(images=Path(images), db_names=db_names, queries=dict(queries),
                 build_map=build, map_settings=scene_map.map_settings(sfm, holdout),
                 gt=dict(gt or {}), sfm=Path(sfm), holdout=holdout)
