"""The torch datasets training reads: cached samples and on-the-fly synthetic renders.

Both apply outlier control (spec §1.7) when an item is read, with a generator seeded by
(seed, epoch, item), so samples are stored raw and every epoch draws afresh yet reproducibly.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from .cache_format import SampleCache
from .samples import MatchingSample, item_rng, maybe_control_outliers, to_tensors

NATURAL_STREAM = 1  # item_rng key of the natural-or-controlled draw (outlier control uses none)


def _controlled(sample: MatchingSample | None, rate, npts, seed: int, epoch: int, i: int,
                natural_fraction: float) -> MatchingSample | None:
    """Outlier control, or with probability ``natural_fraction`` the sample as it is (its
    natural ratio), both drawn per (seed, epoch, item)."""
    if natural_fraction > 0 and item_rng(seed, epoch, i, NATURAL_STREAM).random() < \
            natural_fraction:
        return sample
    return maybe_control_outliers(sample, rate, npts, seed, epoch, i)


def _item(sample: MatchingSample | None) -> dict | None:
    return None if sample is None else {**to_tensors(sample), "name": sample.name}


class CachedSampleDataset(torch.utils.data.Dataset):
    """Tensors of a cache's samples with outlier control drawn per (seed, epoch, item).

    Training: ``outlier_rate=(0.5, 0.5), npts=(100, 1024)`` (spec §1.7); validation as the
    reference: ``(0.0, 1.0), (10, 1024)``; ``None`` returns the stored sample. Items that
    control drops are None; use :func:`collate_samples`. Call :meth:`set_epoch` each epoch, with
    the fraction of items to take at their natural ratio (a schedule towards localization's).
    """

    def __init__(self, path: Path, outlier_rate: tuple[float, float] | None = (0.5, 0.5),
                 npts: tuple[int, int] = (100, 1024), seed: int = 0):
        self.cache = SampleCache(path)
        self.outlier_rate, self.npts, self.seed, self.epoch = outlier_rate, npts, seed, 0
        self.natural_fraction = 0.0

    def set_epoch(self, epoch: int, natural_fraction: float = 0.0) -> None:
        self.epoch, self.natural_fraction = epoch, natural_fraction

    def __len__(self) -> int:
        return len(self.cache)

    def sample(self, i: int) -> MatchingSample | None:
        return _controlled(self.cache[i], self.outlier_rate, self.npts, self.seed, self.epoch,
                           i, self.natural_fraction)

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
        self.natural_fraction = 0.0

    def set_epoch(self, epoch: int, natural_fraction: float = 0.0) -> None:
        self.epoch, self.natural_fraction = epoch, natural_fraction

    def __len__(self) -> int:
        return self.length

    def sample(self, i: int) -> MatchingSample | None:
        if not 0 <= i < self.length:
            raise IndexError(i)
        index = self.epoch * self.length + i if self.vary_by_epoch else i
        raw = self.source.sample(index, self.seed)
        return _controlled(raw, self.outlier_rate, self.npts, self.seed, self.epoch, i,
                           self.natural_fraction)

    def __getitem__(self, i: int) -> dict | None:
        return _item(self.sample(i))


def collate_samples(batch: Sequence[dict | None]) -> list[dict]:
    """A batch as a list of per-sample dicts (sizes differ), dropped samples removed."""
    return [item for item in batch if item is not None]
