"""hloc text formats: pair files, query lists with intrinsics, pose (results) files."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from .atomic import write_text_atomic


def _lines(path: Path) -> Iterable[tuple[int, list[str]]]:
    """Non-empty, non-comment lines split on whitespace, with 1-based line numbers."""
    path = Path(path)
    if not path.is_file():
        raise DgclocError("file not found", path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DgclocError(f"cannot read: {err}", path) from None
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line.split()


def read_pairs(path: Path) -> dict[str, list[str]]:
    """Pairs ``query db`` per line; repeated query lines give its ranked top-k list."""
    retrieval: dict[str, list[str]] = {}
    for number, tokens in _lines(path):
        if len(tokens) != 2:
            raise DgclocError(f"line {number}: expected 'query_name db_name', got {tokens}", path)
        retrieval.setdefault(tokens[0], []).append(tokens[1])
    return retrieval


def write_pairs(path: Path, retrieval: Mapping[str, Iterable[str]]) -> None:
    """Write hloc pairs; like hloc, joined by newlines without a trailing newline."""
    lines = [f"{q} {db}" for q, dbs in retrieval.items() for db in dbs]
    for line in lines:
        if len(line.split()) != 2:
            raise DgclocError(f"image names must not contain whitespace: {line!r}", path)
    write_text_atomic(path, "\n".join(lines))


def pair_file(given: Path | str | None, defaults: Iterable[Path]) -> Path | None:
    """A pair file to use: ``"default"`` = the first existing of ``defaults`` (or none),
    ``None`` = none (retrieve instead), a path = that file, which must exist."""
    if given is None:
        return None
    if given == "default":
        return next((p for p in defaults if p.is_file()), None)
    if not Path(given).is_file():
        raise DgclocError("pair file not found", given)
    return Path(given)


def read_query_list(path: Path) -> dict[str, Camera]:
    """Query list with intrinsics: ``name MODEL width height params...`` (COLMAP models)."""
    queries: dict[str, Camera] = {}
    for number, tokens in _lines(path):
        if len(tokens) < 5:
            raise DgclocError(
                f"line {number}: expected 'name MODEL width height params...', got {tokens}", path
            )
        name, model, width, height, *params = tokens
        try:
            queries[name] = Camera(model, int(width), int(height), tuple(map(float, params)))
        except ValueError as err:
            raise DgclocError(f"line {number}: {err}", path) from None
    if not queries:
        raise DgclocError("no queries listed", path)
    return queries


def write_query_list(path: Path, queries: Mapping[str, Camera]) -> None:
    lines = [
        " ".join([name, cam.model, str(cam.width), str(cam.height), *map(repr, cam.params)])
        for name, cam in queries.items()
    ]
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_poses(path: Path) -> dict[str, Rigid3d]:
    """hloc results: ``name qw qx qy qz tx ty tz``, the ``cam_from_world`` pose."""
    poses: dict[str, Rigid3d] = {}
    for number, tokens in _lines(path):
        if len(tokens) != 8:
            raise DgclocError(f"line {number}: expected 'name qw qx qy qz tx ty tz'", path)
        try:
            values = np.array([float(v) for v in tokens[1:]])
            if not np.all(np.isfinite(values)):
                raise ValueError("non-finite value")
            poses[tokens[0]] = Rigid3d.from_quat_wxyz(values[:4], values[4:])
        except ValueError as err:
            raise DgclocError(f"line {number}: {err}", path) from None
    return poses


def format_pose(name: str, cam_from_world: Rigid3d) -> str:
    values = [*cam_from_world.quat_wxyz, *cam_from_world.translation]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite pose for {name}")
    return " ".join([name, *(f"{v:.12g}" for v in values)])


def write_poses(path: Path, poses: Mapping[str, Rigid3d]) -> None:
    """Write only real estimates: a query that failed is absent, never given a made-up pose."""
    write_text_atomic(path, "".join(format_pose(n, p) + "\n" for n, p in poses.items()))
