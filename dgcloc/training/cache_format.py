"""The training-sample cache file: one HDF5 file of :class:`MatchingSample` groups.

Layout: root attrs ``format`` = ``dgcloc-training-samples``, ``version``, ``source`` (JSON of
the source's ``describe()``), ``seed``, ``count``, ``next_index`` (the source index to
resume from), ``complete``; one group per sample ``samples/<8-digit order>`` with datasets
``keypoints2d bearings2d colors2d bearings3d colors3d xyz3d gt_pairs query_R query_t db_R
db_t`` and attrs ``name``, ``camera`` (``MODEL W H params…``), ``source_index``. Samples are
stored raw; outlier control is applied when they are read for training
(:mod:`dgcloc.training.datasets`). Building, resuming and extending a cache from a sample
source is :mod:`dgcloc.training.cache`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import h5py

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..io.atomic import atomic_path
from ..io.h5 import open_h5
from .samples import MatchingSample

CACHE_FORMAT = "dgcloc-training-samples"
CACHE_VERSION = 1
_ARRAYS = ("keypoints2d", "bearings2d", "colors2d", "bearings3d", "colors3d", "xyz3d",
           "gt_pairs")


def write_sample(group: h5py.Group, sample: MatchingSample, source_index: int = -1) -> None:
    for key in _ARRAYS:
        group.create_dataset(key, data=getattr(sample, key))
    for key, pose in (("query", sample.query_cam_from_world), ("db", sample.db_cam_from_world)):
        group.create_dataset(f"{key}_R", data=pose.rotation)
        group.create_dataset(f"{key}_t", data=pose.translation)
    group.attrs["name"] = sample.name
    group.attrs["camera"] = " ".join(sample.query_camera.to_tokens())
    group.attrs["source_index"] = source_index


def read_sample(group: h5py.Group, path: Path) -> MatchingSample:
    """One sample group; a malformed group raises :class:`DgclocError` naming the file."""
    try:
        return MatchingSample(
            name=str(group.attrs["name"]),
            **{key: group[key][()] for key in _ARRAYS},
            query_cam_from_world=Rigid3d(group["query_R"][()], group["query_t"][()]),
            db_cam_from_world=Rigid3d(group["db_R"][()], group["db_t"][()]),
            query_camera=Camera.from_tokens(str(group.attrs["camera"]).split()),
        )
    except (KeyError, ValueError) as err:
        raise DgclocError(f"corrupt sample {group.name} ({err})", path) from None


def check_format(fd: h5py.File, path: Path) -> None:
    """Refuse a file that is not a cache of this version."""
    if fd.attrs.get("format") != CACHE_FORMAT:
        raise DgclocError("not a dgcloc training-sample cache", path)
    if fd.attrs.get("version") != CACHE_VERSION:
        raise DgclocError(f"cache version {fd.attrs.get('version')}, this dgcloc reads "
                          f"{CACHE_VERSION}: rebuild it", path)


def group_name(i: int) -> str:
    """The group of the ``i``-th stored sample."""
    return f"samples/{i:08d}"


def init_file(fd: h5py.File, describe: dict, seed: int) -> None:
    """The root attrs and the empty sample group of a new cache."""
    fd.attrs["format"] = CACHE_FORMAT
    fd.attrs["version"] = CACHE_VERSION
    fd.attrs["source"] = json.dumps(describe, sort_keys=True)
    fd.attrs["seed"] = seed
    fd.attrs["count"] = 0
    fd.attrs["next_index"] = 0
    fd.attrs["complete"] = False
    fd.create_group("samples")


def write_samples(path: Path, samples: Iterable[MatchingSample], source: dict | None = None,
                  seed: int = 0) -> Path:
    """Write samples to a new cache file, atomically."""
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as fd:
        init_file(fd, source or {"kind": "list"}, seed)
        count = 0
        for count, sample in enumerate(samples, 1):
            write_sample(fd.create_group(group_name(count - 1)), sample, count - 1)
        fd.attrs["count"] = fd.attrs["next_index"] = count
        fd.attrs["complete"] = True
    return path


class SampleCache:
    """Read access to a cache file; opened lazily per process (safe with DataLoader workers)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fd: h5py.File | None = None
        self._pid = -1
        fd = self._file()
        self.count = int(fd.attrs["count"])
        self.source = json.loads(fd.attrs["source"])
        self.seed = int(fd.attrs["seed"])

    def _file(self) -> h5py.File:
        if self._fd is None or self._pid != os.getpid():
            self._fd = open_h5(self.path, "r")
            self._pid = os.getpid()
            check_format(self._fd, self.path)
        return self._fd

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> MatchingSample:
        if not -self.count <= i < self.count:
            raise IndexError(i)
        return read_sample(self._file()[group_name(i % self.count)], self.path)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_fd": None, "_pid": -1}

    def close(self) -> None:
        if self._fd is not None:
            self._fd.close()
            self._fd = None


def read_samples(path: Path) -> list[MatchingSample]:
    cache = SampleCache(path)
    try:
        return [cache[i] for i in range(len(cache))]
    finally:
        cache.close()
