"""Benchmark datasets (7Scenes, Cambridge Landmarks) turned into dgcloc inputs.

Every adapter returns a :class:`dgcloc.scene.Scene` (made by :func:`benchmark_scene`): the
image root, the query cameras and their ground-truth poses, the database images, the
retrieval pairs of the protocol and either a COLMAP model of the database images (SfM route)
or a builder of the descriptor-free map straight from depth (depth route), with the route's
:class:`Protocol`. :func:`write_generic_scene` writes it as the hloc text files that
``dgcloc localize`` reads, so every route can also be run from the command line. Where the
data come from: :mod:`dgcloc.datasets.check` and ``docs/datasets.md``.

This file only re-exports the public names; the modules of the package import each other
(:mod:`.base` for the shared types), never this file.
"""

from .base import (
    BENCHMARK_PROTOCOLS,
    GOMATCH_THRESHOLDS,
    HLOC_THRESHOLDS,
    Protocol,
    benchmark_scene,
)
from .generic import GenericScene, write_generic_scene
from .registry import DATASETS, DatasetInfo, prepare_scene

__all__ = [
    "BENCHMARK_PROTOCOLS", "DATASETS", "GOMATCH_THRESHOLDS", "HLOC_THRESHOLDS", "DatasetInfo",
    "GenericScene", "Protocol", "benchmark_scene", "prepare_scene", "write_generic_scene",
]
