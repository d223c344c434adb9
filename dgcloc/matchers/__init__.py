"""2D-3D matchers, selected by name (``dgcloc match --matcher NAME``).

A matcher turns one query and its retrieved database images into 2D-3D correspondences.
New matchers register themselves with :func:`register`. The built-in ones are imported only
when asked for by name, so a ``sift-nn`` run never imports torch (DGC-GNN's dependency).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from .base import DatabaseView, Matcher, Matches2D3D, QueryView, merge_matches

_REGISTRY: dict[str, Callable[..., Matcher]] = {}
# Built-in matcher name -> the module that registers it.
_BUILTIN = {"sift-nn": "dgcloc.matchers.sift_nn", "dgcgnn": "dgcloc.matchers.dgcgnn",
            "xfeat-nn": "dgcloc.matchers.xfeat", "lighterglue": "dgcloc.matchers.xfeat"}


def register(name: str):
    def wrap(factory: Callable[..., Matcher]):
        _REGISTRY[name] = factory
        return factory

    return wrap


def available() -> list[str]:
    return sorted(set(_REGISTRY) | set(_BUILTIN))


def _factory(name: str) -> Callable[..., Matcher]:
    from ..errors import DgclocError

    if name not in _REGISTRY and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    if name not in _REGISTRY:
        raise DgclocError(f"unknown matcher {name!r}; available: {', '.join(available())}")
    return _REGISTRY[name]


def create(name: str, **options) -> Matcher:
    return _factory(name)(**options)


def required_detector(name: str) -> str | None:
    """The keypoint detector whose descriptors the matcher needs (its ``detector``
    attribute); None: any keypoints (DGC-GNN)."""
    return getattr(_factory(name), "detector", None)


def native_detector(name: str) -> str:
    """The keypoints a matcher runs on unless told otherwise: its descriptors', else SIFT."""
    return required_detector(name) or "sift"


__all__ = [
    "DatabaseView",
    "Matcher",
    "Matches2D3D",
    "QueryView",
    "available",
    "create",
    "merge_matches",
    "register",
    "native_detector",
    "required_detector",
]
