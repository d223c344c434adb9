"""Training-sample caches (one HDF5 file) and the torch datasets training reads.

Layout: root attrs ``format`` = ``dgcloc-training-samples``, ``version``, ``source`` (JSON of
the source's ``describe()``), ``seed``, ``count``, ``next_index`` (the source index to
resume from), ``complete``; one group per sample ``samples/<8-digit order>`` with datasets
``keypoints2d bearings2d colors2d bearings3d colors3d xyz3d gt_pairs query_R query_t db_R
db_t`` and attrs ``name``, ``camera`` (``MODEL W H params…``), ``source_index``.

Writing is atomic: :func:`write_samples` goes through :func:`dgcloc.io.atomic.atomic_path`;
:func:`build_cache` appends to a hidden ``.<name>.partial`` beside the output (flushed after
every sample, so an interrupted build resumes where it stopped) and renames it into place
when done. Extending a finished cache copies it to the partial file first, so the old file
stays valid until the new one replaces it. Samples are stored raw; outlier control is
applied on the fly by the datasets with a per-(seed, epoch, item) generator.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol

import h5py
import torch
from rich.progress import Progress

from ..errors import DgclocError
from ..geometry import Camera, Rigid3d
from ..io.atomic import atomic_path
from ..io.features import open_h5
from .samples import MatchingSample, maybe_control_outliers, to_tensors

CACHE_FORMAT = "dgcloc-training-samples"
CACHE_VERSION = 1
_ARRAYS = ("keypoints2d", "bearings2d", "colors2d", "bearings3d", "colors3d", "xyz3d",
           "gt_pairs")


class SampleSource(Protocol):
    """What :func:`build_cache` needs: deterministic ``sample(index, seed)`` (None = skip)
    and a JSON-able ``describe()``; ``len()`` for finite sources (TypeError if unlimited)."""

    def sample(self, index: int, seed: int = 0) -> MatchingSample | None: ...

    def describe(self) -> dict: ...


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


def _check_format(fd: h5py.File, path: Path) -> None:
    if fd.attrs.get("format") != CACHE_FORMAT:
        raise DgclocError("not a dgcloc training-sample cache", path)
    if fd.attrs.get("version") != CACHE_VERSION:
        raise DgclocError(f"cache version {fd.attrs.get('version')}, this dgcloc reads "
                          f"{CACHE_VERSION}: rebuild it", path)


def _group_name(i: int) -> str:
    return f"samples/{i:08d}"


def _init_file(fd: h5py.File, describe: dict, seed: int) -> None:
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
        _init_file(fd, source or {"kind": "list"}, seed)
        count = 0
        for count, sample in enumerate(samples, 1):
            write_sample(fd.create_group(_group_name(count - 1)), sample, count - 1)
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
            _check_format(self._fd, self.path)
        return self._fd

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> MatchingSample:
        if not -self.count <= i < self.count:
            raise IndexError(i)
        return read_sample(self._file()[_group_name(i % self.count)], self.path)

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


def _source_length(source: SampleSource) -> int | None:
    try:
        return len(source)  # type: ignore[arg-type]
    except TypeError:
        return None


def build_cache(
    source: SampleSource,
    out: Path,
    n: int | None = None,
    seed: int = 0,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write ``n`` samples of ``source`` (all of a finite source when None) to ``out``.

    Resumes an interrupted build and extends a finished one with fewer samples; a file from
    another source or seed is refused (use ``overwrite``). Samples the source skips (None)
    are not counted.
    """
    out = Path(out)
    partial = out.with_name(f".{out.name}.partial")
    total = _source_length(source)
    if n is None and total is None:
        raise DgclocError("an unlimited source needs a sample count (n)")
    if overwrite:
        out.unlink(missing_ok=True)
        partial.unlink(missing_ok=True)
    describe = json.dumps(source.describe(), sort_keys=True)
    if not partial.exists() and out.exists():
        with open_h5(out, "r") as fd:
            _check_format(fd, out)
            _check_same(fd, describe, seed, out)
            done = int(fd.attrs["count"])
            exhausted = total is not None and int(fd.attrs["next_index"]) >= total
            if (n is not None and done >= n) or exhausted:
                return out
        shutil.copyfile(out, partial)
    out.parent.mkdir(parents=True, exist_ok=True)
    with _open_partial(partial) as fd:
        if "format" not in fd.attrs:
            _init_file(fd, json.loads(describe), seed)
        _check_format(fd, partial)
        _check_same(fd, describe, seed, partial)
        count, index = int(fd.attrs["count"]), int(fd.attrs["next_index"])
        for stale in [k for k in fd["samples"] if int(k) >= count]:  # half-written last sample
            del fd["samples"][stale]
        target = n if n is not None else total
        end = total if total is not None else None
        with Progress(disable=not progress) as bar:
            task = bar.add_task("train-data", total=target, completed=min(count, target))
            while count < target and (end is None or index < end):
                sample = source.sample(index, seed)
                if sample is not None:
                    write_sample(fd.create_group(_group_name(count)), sample, index)
                    count += 1
                    bar.advance(task)
                index += 1
                fd.attrs["count"], fd.attrs["next_index"] = count, index
                fd.flush()
        fd.attrs["complete"] = True
    os.replace(partial, out)
    return out


def _open_partial(partial: Path) -> h5py.File:
    """The build file, opened to create or resume. It is created with HDF5's default
    (oldest) format on purpose: the newest superblock marks a file open for writing, and a
    build killed mid-way would leave a file that no later run could open to resume."""
    try:
        return h5py.File(partial, "a")
    except (OSError, ValueError) as err:
        raise DgclocError(f"cannot resume the interrupted build ({err}); start afresh with "
                          "overwrite (--overwrite)", partial) from None


def _check_same(fd: h5py.File, describe: str, seed: int, path: Path) -> None:
    if fd.attrs.get("source") != describe or int(fd.attrs.get("seed", -1)) != seed:
        raise DgclocError("cache was built from another source or seed (use a new file, or "
                          "overwrite)", path)


def _item(sample: MatchingSample | None) -> dict | None:
    return None if sample is None else {**to_tensors(sample), "name": sample.name}


class CachedSampleDataset(torch.utils.data.Dataset):
    """Tensors of a cache's samples with outlier control drawn per (seed, epoch, item).

    Training: ``outlier_rate=(0.5, 0.5), npts=(100, 1024)`` (spec §1.7); validation as the
    reference: ``(0.0, 1.0), (10, 1024)``; ``None`` returns the stored sample. Items that
    control drops are None; use :func:`collate_samples`. Call :meth:`set_epoch` each epoch.
    """

    def __init__(self, path: Path, outlier_rate: tuple[float, float] | None = (0.5, 0.5),
                 npts: tuple[int, int] = (100, 1024), seed: int = 0):
        self.cache = SampleCache(path)
        self.outlier_rate, self.npts, self.seed, self.epoch = outlier_rate, npts, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.cache)

    def sample(self, i: int) -> MatchingSample | None:
        return maybe_control_outliers(
            self.cache[i], self.outlier_rate, self.npts, self.seed, self.epoch, i)

    def __getitem__(self, i: int) -> dict | None:
        return _item(self.sample(i))


class SyntheticDataset(torch.utils.data.Dataset):
    """On-the-fly renders: item i of epoch e is synthetic sample ``e·length + i`` (new scenes
    every epoch; ``vary_by_epoch=False`` repeats them), then outlier control as above."""

    def __init__(self, source, length: int, seed: int = 0,
                 outlier_rate: tuple[float, float] | None = (0.5, 0.5),
                 npts: tuple[int, int] = (100, 1024), vary_by_epoch: bool = True):
        self.source, self.length, self.seed = source, length, seed
        self.outlier_rate, self.npts, self.vary_by_epoch, self.epoch = (
            outlier_rate, npts, vary_by_epoch, 0)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def sample(self, i: int) -> MatchingSample | None:
        if not 0 <= i < self.length:
            raise IndexError(i)
        index = self.epoch * self.length + i if self.vary_by_epoch else i
        raw = self.source.sample(index, self.seed)
        return maybe_control_outliers(raw, self.outlier_rate, self.npts, self.seed, self.epoch, i)

    def __getitem__(self, i: int) -> dict | None:
        return _item(self.sample(i))


def collate_samples(batch: Sequence[dict | None]) -> list[dict]:
    """A batch as a list of per-sample dicts (sizes differ), dropped samples removed."""
    return [item for item in batch if item is not None]


def make_source(
    kind: str,
    *,
    images: Sequence[Path] = (),
    sfm: Sequence[Path] = (),
    megadepth: Path | None = None,
    scenes: Sequence[str] = (),
    rgbd: Sequence[Path] = (),
    rgbd_format: str = "7scenes",
    pairs: Path | None = None,
    textures: Sequence[Path] = (),
    kinds: Sequence[str] | None = None,
    db_per_query: int = 1,
    min_partners: int | None = None,
    outlier_rate: tuple[float, float] | None = None,
    work_dir: Path | None = None,
    trust_pickle: bool = False,
):
    """The sample source the CLI options describe (see :func:`main`).

    ``trust_pickle`` allows MegaDepth's pickled ``scene_info`` npz (``--trust-pickle``);
    without it they are refused, since unpickling a crafted file runs its code.
    """
    from .rgbd_samples import RgbdSampleConfig, RgbdSource, read_7scenes, read_scannet
    from .sfm_samples import SfmSampleConfig, SfmScene, SfmSource, colmap_scene_from_images
    from .synthetic import KINDS, SyntheticConfig, SyntheticSource, TextureBank

    if kind == "sfm":
        config = SfmSampleConfig(db_per_query=db_per_query, outlier_rate=outlier_rate,
                                 min_partners=3 if min_partners is None else min_partners)
        if megadepth is not None:
            if not scenes:
                raise DgclocError("MegaDepth needs at least one --scene")
            return SfmSource([SfmScene.from_megadepth(megadepth, s, trust_pickle)
                              for s in scenes], config)
        if not images:
            raise DgclocError("sfm needs --images (with --sfm models, or to reconstruct), or "
                              "--megadepth with --scene")
        if sfm and len(sfm) != len(images):
            raise DgclocError(f"{len(images)} --images folders but {len(sfm)} --sfm models")
        if sfm:
            return SfmSource([SfmScene.from_colmap(m, i) for m, i in zip(sfm, images,
                                                                           strict=True)], config)
        if work_dir is None:
            raise DgclocError("reconstructing --images needs a work folder")
        return SfmSource([colmap_scene_from_images(Path(i), Path(work_dir) / f"{k:02d}")
                          for k, i in enumerate(images)], config)
    if kind == "rgbd":
        if not rgbd:
            raise DgclocError("rgbd needs --rgbd scene folders")
        readers = {"7scenes": read_7scenes, "scannet": read_scannet}
        if rgbd_format not in readers:
            raise DgclocError(f"unknown RGB-D format {rgbd_format!r}: use {sorted(readers)}")
        frames = [f for folder in rgbd for f in readers[rgbd_format](Path(folder))]
        config = RgbdSampleConfig(db_per_query=db_per_query, outlier_rate=outlier_rate,
                                  min_partners=1 if min_partners is None else min_partners)
        if pairs is not None:
            return RgbdSource.from_pairs_file(frames, pairs, config)
        return RgbdSource(frames, config)
    if kind == "synthetic":
        if not textures:
            raise DgclocError("synthetic needs --textures image folders")
        config = SyntheticConfig(kinds=tuple(kinds or KINDS), outlier_rate=outlier_rate)
        return SyntheticSource(TextureBank.from_folders(list(textures)), config)
    raise DgclocError(f"unknown sample source {kind!r}: use sfm, rgbd or synthetic")


def main(
    kind: str,
    output: Path,
    n: int | None = None,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    **options,
) -> Path:
    """``dgcloc train-data {sfm,rgbd,synthetic}``: build (or resume/extend) a sample cache.

    ``options`` are :func:`make_source`'s (``trust_pickle=True`` for ``--trust-pickle``,
    MegaDepth's pickled scene info); reconstructions for ``sfm --images`` without
    ``--sfm`` go to ``<output stem>-sfm/`` beside the output unless ``work_dir`` is given.
    """
    output = Path(output)
    options.setdefault("work_dir", output.with_name(f"{output.stem}-sfm"))
    return build_cache(make_source(kind, **options), output, n, seed, progress, overwrite)
