"""Building training-sample caches from sample sources: ``dgcloc train-data``.

:func:`build_cache` writes a source's samples into a cache file (:mod:`.cache_format`);
:func:`make_source` turns the ``train-data`` options into a source (SfM / MegaDepth, RGB-D,
synthetic) and :func:`main` does both (``dgcloc/cli.py`` parses the options).

Writing is atomic: :func:`build_cache` appends to a hidden ``.<name>.partial`` beside the
output (flushed after every sample, so an interrupted build resumes where it stopped) and
renames it into place when done. Extending a finished cache copies it to the partial file
first, so the old file stays valid until the new one replaces it.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Protocol

import h5py
from rich.progress import Progress

from ..errors import DgclocError
from ..io.h5 import open_h5
from .cache_format import check_format, group_name, init_file, write_sample
from .samples import MatchingSample


class SampleSource(Protocol):
    """What :func:`build_cache` needs: deterministic ``sample(index, seed)`` (None = skip)
    and a JSON-able ``describe()``; ``len()`` for finite sources (TypeError if unlimited)."""

    def sample(self, index: int, seed: int = 0) -> MatchingSample | None: ...

    def describe(self) -> dict: ...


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
            check_format(fd, out)
            _check_same(fd, describe, seed, out)
            done = int(fd.attrs["count"])
            exhausted = total is not None and int(fd.attrs["next_index"]) >= total
            if (n is not None and done >= n) or exhausted:
                return out
        shutil.copyfile(out, partial)
    out.parent.mkdir(parents=True, exist_ok=True)
    with _open_partial(partial) as fd:
        if "format" not in fd.attrs:
            init_file(fd, json.loads(describe), seed)
        check_format(fd, partial)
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
                    write_sample(fd.create_group(group_name(count)), sample, index)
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
    detector: str = "sift",
):
    """The sample source the CLI options describe (see :func:`main`).

    ``trust_pickle`` allows MegaDepth's pickled ``scene_info`` npz (``--trust-pickle``);
    without it they are refused, since unpickling a crafted file runs its code.
    """
    from ..datasets.sevenscenes import scene_frames
    from .render import TextureBank
    from .rgbd_samples import RgbdSampleConfig, RgbdSource, read_scannet
    from .sfm_samples import (
        TRAIN_EXTRACT,
        SfmSampleConfig,
        SfmScene,
        SfmSource,
        colmap_scene_from_images,
        scene_for,
    )
    from .synthetic import KINDS, SyntheticConfig, SyntheticSource

    if detector != "sift" and kind != "sfm":
        raise DgclocError(f"--detector {detector} is for sfm samples; {kind} samples use SIFT")
    if kind == "sfm":
        extract = replace(TRAIN_EXTRACT, detector=detector)
        config = SfmSampleConfig(db_per_query=db_per_query, outlier_rate=outlier_rate,
                                 min_partners=3 if min_partners is None else min_partners,
                                 extract=extract)
        if megadepth is not None:
            if detector != "sift":
                raise DgclocError("MegaDepth samples are built on SIFT keypoints only")
            if not scenes:
                raise DgclocError("MegaDepth needs at least one --scene")
            return SfmSource([SfmScene.from_megadepth(megadepth, s, trust_pickle)
                              for s in scenes], config)
        if not images:
            raise DgclocError("sfm needs --images (with --sfm models, or to reconstruct), or "
                              "--megadepth with --scene")
        if sfm and len(sfm) != len(images):
            raise DgclocError(f"{len(images)} --images folders but {len(sfm)} --sfm models")
        if megadepth is None and detector != "sift" and work_dir is None:
            raise DgclocError("samples on learned keypoints need a work folder (the model is "
                              "re-triangulated on them)")
        if sfm:
            return SfmSource([scene_for(m, i, Path(work_dir or ".") / f"{k:02d}", extract)
                              for k, (m, i) in enumerate(zip(sfm, images, strict=True))],
                             config)
        if work_dir is None:
            raise DgclocError("reconstructing --images needs a work folder")
        return SfmSource([colmap_scene_from_images(Path(i), Path(work_dir) / f"{k:02d}",
                                                   extract=extract)
                          for k, i in enumerate(images)], config)
    if kind == "rgbd":
        if not rgbd:
            raise DgclocError("rgbd needs --rgbd scene folders")
        readers = {"7scenes": scene_frames, "scannet": read_scannet}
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
