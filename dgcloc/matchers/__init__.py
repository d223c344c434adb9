"""2D-3D matchers, selected by name (``dgcloc match --matcher NAME``).

A matcher turns one query and its retrieved database images into 2D-3D correspondences.
New matchers register themselves with :func:`register`; a matcher's ``config`` attribute
(a dataclass) declares its options, which :func:`check_options` checks, so the command line
needs no knowledge of which option belongs to which matcher. The built-in ones are imported
only when asked for by name, so a ``sift-nn`` run never imports torch (DGC-GNN's dependency).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from pathlib import Path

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


def config_of(name: str) -> type:
    """The dataclass of a matcher's options (its factory's ``config`` attribute)."""
    return _factory(name).config


def _owners(option: str) -> list[str]:
    return [name for name in available()
            if option in {f.name for f in dataclasses.fields(config_of(name))}]


def check_options(name: str, options: Mapping[str, object],
                  flags: Mapping[str, str] | None = None) -> dict:
    """``options`` checked against the matcher's declared config, before any stage runs: an
    option of another matcher, or a bad value, is refused in one line. ``flags`` names an
    option as the command line spells it (``threshold`` → ``--match-threshold``)."""
    from ..errors import DgclocError

    config = config_of(name)
    known = {f.name for f in dataclasses.fields(config)}
    for key in options:
        if key not in known:
            flag = (flags or {}).get(key, key)
            owners = _owners(key)
            where = (f"an option of {' and '.join(owners)}, not of {name}" if owners
                     else f"not an option of {name} (its options: {', '.join(sorted(known))})")
            raise DgclocError(f"{flag} is {where}")
    config(**options)  # a bad value is refused now, in the config's own words
    return dict(options)


def parse_option(name: str, text: str) -> tuple[str, object]:
    """``KEY=VALUE`` as the matcher's config field ``KEY``, typed by its default value."""
    from ..errors import DgclocError

    key, sep, value = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(config_of(name))}
    if not sep or key not in fields:
        raise DgclocError(f"--matcher-option takes KEY=VALUE with KEY one of "
                          f"{', '.join(sorted(fields))} for {name}, got {text!r}")
    default = fields[key].default
    try:
        if isinstance(default, bool):
            if value.lower() not in ("true", "false"):
                raise ValueError(value)
            return key, value.lower() == "true"
        if isinstance(default, (int, float)):
            return key, type(default)(value)
        return key, Path(value) if default is None else value
    except ValueError:
        raise DgclocError(f"--matcher-option {key}: {value!r} is not a "
                          f"{type(default).__name__}") from None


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
    "check_options",
    "config_of",
    "create",
    "merge_matches",
    "register",
    "native_detector",
    "parse_option",
    "required_detector",
]
