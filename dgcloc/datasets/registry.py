"""The benchmarks dgcloc knows (:data:`DATASETS`) and :func:`prepare_scene`, which picks the
adapter of a (dataset, scene, route)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import DgclocError
from ..scene import Route, Scene
from . import cambridge, sevenscenes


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
    **options,
) -> Scene:
    """The :class:`~dgcloc.scene.Scene` of one dataset scene under its route's protocol;
    ``options`` go to the adapter (paths of the model, pairs and lists; ``calibration`` for
    the depth route; ``gt``, ``reference`` and ``size`` for Cambridge)."""
    if dataset not in DATASETS:
        raise DgclocError(f"unknown dataset {dataset!r}; datasets: {', '.join(DATASETS)}")
    info = DATASETS[dataset]
    if route not in info.routes:
        raise DgclocError(f"{dataset} has no {route!r} route; routes: {', '.join(info.routes)}")
    scene = info.scene(scene)
    if dataset == "7scenes" and route == "depth":
        return sevenscenes.prepare_depth(root, scene, **options)
    if dataset == "7scenes":
        return sevenscenes.prepare_sfm(root, scene, workdir, **options)
    return cambridge.prepare_sfm(root, scene, workdir, **options)
