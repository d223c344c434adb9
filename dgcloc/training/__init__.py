"""Training data for the DGC-GNN matcher: one sample format, three sources, one cache.

``samples`` defines :class:`MatchingSample` and the supervision (GT pairs §1.6, classifier
labels §3.1, outlier control §1.7; the OT target is the loss's own
:func:`dgcloc.model.losses.assignment_mask`); ``sfm_samples`` (COLMAP models, MegaDepth),
``rgbd_samples`` (7-Scenes, ScanNet, on the RGB-D stack of :mod:`dgcloc.datasets.rgbd`) and
``synthetic`` (rendered planar scenes) produce samples, the first two picking pairs with
``pair_selection``; ``cache_format`` is the HDF5 cache file, ``cache`` builds caches from
sources (``dgcloc train-data``) and ``datasets`` serves them as torch datasets.
See docs/training_data.md.
"""

from .cache import build_cache
from .cache_format import SampleCache, read_samples, write_samples
from .datasets import CachedSampleDataset, SyntheticDataset, collate_samples
from .samples import (
    MatchingSample,
    classifier_labels,
    control_outliers,
    ground_truth_pairs,
    to_tensors,
)

__all__ = [
    "CachedSampleDataset",
    "MatchingSample",
    "SampleCache",
    "SyntheticDataset",
    "build_cache",
    "classifier_labels",
    "collate_samples",
    "control_outliers",
    "ground_truth_pairs",
    "read_samples",
    "to_tensors",
    "write_samples",
]
