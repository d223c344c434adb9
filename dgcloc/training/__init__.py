"""Training data for the DGC-GNN matcher: one sample format, three sources, one cache.

``samples`` defines :class:`MatchingSample` and the supervision (GT pairs §1.6, assignment
mask, classifier labels §3.1, outlier control §1.7); ``sfm_samples`` (COLMAP models,
MegaDepth), ``rgbd_samples`` (7-Scenes, ScanNet) and ``synthetic`` (rendered planar scenes)
produce samples; ``cache`` stores them in HDF5 and serves them as torch datasets.
See docs/training_data.md.
"""

from .cache import (
    CachedSampleDataset,
    SampleCache,
    SyntheticDataset,
    build_cache,
    collate_samples,
    read_samples,
    write_samples,
)
from .samples import (
    MatchingSample,
    assignment_mask,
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
    "assignment_mask",
    "build_cache",
    "classifier_labels",
    "collate_samples",
    "control_outliers",
    "ground_truth_pairs",
    "read_samples",
    "to_tensors",
    "write_samples",
]
