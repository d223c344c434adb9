"""2D-3D matchers, selected by name (``dgcloc match --matcher NAME``).

A matcher turns one query and its retrieved database images into 2D-3D correspondences.
New matchers register themselves with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable

from .base import DatabaseView, Matcher, Matches2D3D, QueryView, merge_matches

_REGISTRY: dict[str, Callable[..., Matcher]] = {}


def register(name: str):
    def wrap(factory: Callable[..., Matcher]):
        _REGISTRY[name] = factory
        return factory

    return wrap


def available() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def create(name: str, **options) -> Matcher:
    from ..errors import DgclocError

    _load_builtin()
    if name not in _REGISTRY:
        raise DgclocError(f"unknown matcher {name!r}; available: {', '.join(available())}")
    return _REGISTRY[name](**options)


def _load_builtin() -> None:
    from . import dgcgnn, sift_nn  # noqa: F401


__all__ = [
    "DatabaseView",
    "Matcher",
    "Matches2D3D",
    "QueryView",
    "available",
    "create",
    "merge_matches",
    "register",
]
