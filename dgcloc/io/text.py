"""hloc text formats: pair files, query lists with intrinsics, pose (results) files.

Readers refuse bad content with a :class:`DgclocError` naming the file and line, never
another exception: these files come from users, other tools and downloads.
"""

from __future__ import annotations

import math
import re
import unicodedata
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..log import logger, plural
from .atomic import write_text_atomic

_WINDOWS_DRIVE = re.compile(r"[A-Za-z]:")


def _quote(text: str, limit: int = 60) -> str:
    """``repr`` of user text, shortened so one bad token cannot flood the message."""
    return repr(text if len(text) <= limit else text[:limit] + "…")


def _name_problem(name: object) -> str | None:
    if not isinstance(name, str):
        return f"image name must be text, got {name!r}"
    if not name:
        return "empty image name"
    shown = _quote(name)
    if any(c.isspace() or unicodedata.category(c) in ("Cc", "Cs") for c in name):
        return f"image name {shown} contains whitespace or a control character"
    if "\\" in name:
        return f"image name {shown} contains '\\': separate folders with '/'"
    if name.startswith("/") or _WINDOWS_DRIVE.match(name):
        return f"image name {shown} is an absolute path: give it relative to the image folder"
    parts = name.split("/")
    if ".." in parts:
        return f"image name {shown} points outside the image folder ('..')"
    if "" in parts or "." in parts:
        return f"image name {shown} has an empty or '.' folder component"
    if name.startswith("#"):
        return f"image name {shown} starts with '#', which marks a comment in text files"
    return None


def check_image_name(name: str, path: Path | str | None = None) -> str:
    """Return ``name`` if it is a safe image path relative to the image root.

    Names are ``/``-separated paths under the image folder and keys of the HDF5 files, so
    anything that could escape the folder, alias another name or not survive a text
    file is refused with a :class:`DgclocError` (naming ``path``, the file it came from).
    """
    problem = _name_problem(name)
    if problem is not None:
        raise DgclocError(problem, path)
    return name


def _name(token: str, number: int, path: Path) -> str:
    problem = _name_problem(token)
    if problem is not None:
        raise DgclocError(f"line {number}: {problem}", path)
    return token


def _number(token: str, what: str, number: int, path: Path) -> float:
    try:
        return float(token)
    except ValueError:
        raise DgclocError(f"line {number}: {what} {_quote(token)} is not a number", path) \
            from None


def _integer(token: str, what: str, number: int, path: Path) -> int:
    try:
        return int(token)
    except ValueError:
        raise DgclocError(f"line {number}: {what} {_quote(token)} is not an integer", path) \
            from None


def _lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    """Non-empty, non-comment lines split on whitespace, with 1-based line numbers.

    Lines are counted at ``\\n`` only, as editors and ``grep -n`` do (``splitlines`` would
    also break at form feeds and other rare separators). A UTF-8 byte-order mark is skipped.
    """
    path = Path(path)
    try:
        if not path.is_file():
            raise DgclocError("file not found", path)
        data = path.read_bytes()
    except OSError as err:
        raise DgclocError(f"cannot read: {err.strerror or err}", path) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise DgclocError(f"line {line}: not UTF-8 text", path) from None
    for number, line in enumerate(text.split("\n"), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line.split()


def read_image_list(path: Path) -> list[str]:
    """Image names of a list file: the first column of each line (so a query list is one).

    A repeated name is dropped with a warning, so that no image is processed twice.
    """
    names: dict[str, None] = {}
    repeated = 0
    for number, tokens in _lines(path):
        name = _name(tokens[0], number, path)
        repeated += name in names
        names[name] = None
    if repeated:
        logger.warning(f"{path}: ignored {plural(repeated, 'repeated image name')}")
    if not names:
        raise DgclocError("no image names listed", path)
    return list(names)


def read_pairs(path: Path) -> dict[str, list[str]]:
    """Pairs ``query db`` per line; repeated query lines give its ranked top-k list.

    A repeated pair is dropped (keeping the rank of its first line), else it would take
    the place of another image in the top-k.
    """
    retrieval: dict[str, list[str]] = {}
    seen: set[tuple[str, str]] = set()
    duplicates = self_pairs = 0
    for number, tokens in _lines(path):
        if len(tokens) != 2:
            raise DgclocError(
                f"line {number}: expected 'query_name db_name', "
                f"got {plural(len(tokens), 'field')}", path
            )
        query, db = (_name(t, number, path) for t in tokens)
        if (query, db) in seen:
            duplicates += 1
            continue
        seen.add((query, db))
        self_pairs += query == db
        retrieval.setdefault(query, []).append(db)
    if duplicates:
        logger.warning(
            f"{path}: ignored {plural(duplicates, 'repeated pair')} (kept the first of each)"
        )
    if self_pairs:
        logger.warning(f"{path}: {plural(self_pairs, 'self-pair')} (an image paired with itself)")
    return retrieval


def write_pairs(path: Path, retrieval: Mapping[str, Iterable[str]]) -> None:
    """Write hloc pairs; like hloc, joined by newlines without a trailing newline."""
    lines = [
        f"{check_image_name(q, path)} {check_image_name(db, path)}"
        for q, dbs in retrieval.items()
        for db in dbs
    ]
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
    listed_on: dict[str, int] = {}
    for number, tokens in _lines(path):
        if len(tokens) < 5:
            raise DgclocError(
                f"line {number}: expected 'name MODEL width height params...', "
                f"got {plural(len(tokens), 'field')}", path
            )
        name, model, width, height, *params = tokens
        name = _name(name, number, path)
        if name in listed_on:
            raise DgclocError(
                f"line {number}: query {_quote(name)} is already listed on line "
                f"{listed_on[name]}", path
            )
        size = _integer(width, "width", number, path), _integer(height, "height", number, path)
        values = tuple(_number(p, "camera parameter", number, path) for p in params)
        try:
            queries[name] = Camera(model, *size, values)
        except ValueError as err:
            raise DgclocError(f"line {number}: {err}", path) from None
        listed_on[name] = number
    if not queries:
        raise DgclocError("no queries listed", path)
    return queries


def write_query_list(path: Path, queries: Mapping[str, Camera]) -> None:
    lines = [
        " ".join([check_image_name(name, path), *cam.to_tokens()])
        for name, cam in queries.items()
    ]
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_poses(path: Path) -> dict[str, Rigid3d]:
    """hloc results: ``name qw qx qy qz tx ty tz``, the ``cam_from_world`` pose."""
    poses: dict[str, Rigid3d] = {}
    listed_on: dict[str, int] = {}
    for number, tokens in _lines(path):
        if len(tokens) != 8:
            raise DgclocError(
                f"line {number}: expected 'name qw qx qy qz tx ty tz', "
                f"got {plural(len(tokens), 'field')}", path
            )
        name = _name(tokens[0], number, path)
        if name in listed_on:
            raise DgclocError(
                f"line {number}: pose of {_quote(name)} is already given on line "
                f"{listed_on[name]}", path
            )
        values = np.array([_number(v, "pose value", number, path) for v in tokens[1:]])
        if not np.all(np.isfinite(values)):
            raise DgclocError(f"line {number}: non-finite pose value (nan or inf)", path)
        quat = values[:4]
        largest = np.abs(quat).max()
        if largest == 0:
            raise DgclocError(f"line {number}: invalid quaternion: qw qx qy qz are all 0", path)
        # Scaled first so that huge or tiny (but valid) quaternions keep their direction.
        poses[name] = Rigid3d.from_quat_wxyz(quat / largest, values[4:])
        listed_on[name] = number
    return poses


def format_pose(name: str, cam_from_world: Rigid3d) -> str:
    values = [*cam_from_world.quat_wxyz, *cam_from_world.translation]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite pose for {name}")
    return " ".join([name, *(f"{v:.12g}" for v in values)])


def write_poses(path: Path, poses: Mapping[str, Rigid3d]) -> None:
    """Write only real estimates: a query that failed is absent, never given a made-up pose."""
    write_text_atomic(
        path, "".join(format_pose(check_image_name(n, path), p) + "\n" for n, p in poses.items())
    )
