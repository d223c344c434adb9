"""One training sample format for every data source, and the DGC-GNN supervision on it.

A :class:`MatchingSample` is one query image (2D side: its keypoints) against the 3D points
of one database image (3D side: bearings in the *db* camera frame, spec §0.1, §1.2). The
ground truth comes from reprojection with the query's GT pose (spec §1.6); outlier-rate
control (spec §1.7) and the classifier labels (spec §3.1) are computed on it, so every source
(SfM, RGB-D, synthetic renders) is supervised identically.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch

from ..geometry import Camera, Rigid3d
from ..model.losses import assignment_mask
from ..scene_map import mutual_nearest_neighbours

GT_THRESHOLD = 0.001  # spec §1.6, normalised coordinates (`inls2d_thres`)
CLASSIFIER_THRESHOLD = 0.01  # spec §3.1 (`--rpthres`)
MIN_DEPTH = 1e-9  # points with z below this are behind (or on) the camera plane


@dataclass
class MatchingSample:
    """A query's keypoints against one db image's 3D points, with GT pairs (i3d, i2d)."""

    name: str
    keypoints2d: np.ndarray  # (N, 2) float32 px, hloc convention
    bearings2d: np.ndarray  # (N, 2) float32, undistorted normalised coordinates of the query
    colors2d: np.ndarray  # (N, 3) uint8 RGB
    bearings3d: np.ndarray  # (M, 2) float32, (x/z, y/z) in the db camera frame
    colors3d: np.ndarray  # (M, 3) uint8 RGB
    xyz3d: np.ndarray  # (M, 3) float64 world
    gt_pairs: np.ndarray  # (G, 2) int64 (i3d, i2d)
    query_cam_from_world: Rigid3d
    db_cam_from_world: Rigid3d
    query_camera: Camera

    def __post_init__(self):
        self.keypoints2d = np.asarray(self.keypoints2d, np.float32).reshape(-1, 2)
        self.bearings2d = np.asarray(self.bearings2d, np.float32).reshape(-1, 2)
        self.colors2d = np.asarray(self.colors2d, np.uint8).reshape(-1, 3)
        self.bearings3d = np.asarray(self.bearings3d, np.float32).reshape(-1, 2)
        self.colors3d = np.asarray(self.colors3d, np.uint8).reshape(-1, 3)
        self.xyz3d = np.asarray(self.xyz3d, np.float64).reshape(-1, 3)
        self.gt_pairs = np.asarray(self.gt_pairs, np.int64).reshape(-1, 2)
        n, m = len(self.keypoints2d), len(self.xyz3d)
        if len(self.bearings2d) != n or len(self.colors2d) != n:
            raise ValueError(f"sample {self.name!r}: 2D arrays differ in length")
        if len(self.bearings3d) != m or len(self.colors3d) != m:
            raise ValueError(f"sample {self.name!r}: 3D arrays differ in length")
        if len(self.gt_pairs) and (
            self.gt_pairs.min() < 0
            or self.gt_pairs[:, 0].max() >= m
            or self.gt_pairs[:, 1].max() >= n
        ):
            raise ValueError(f"sample {self.name!r}: GT pair index out of range")

    @property
    def num_2d(self) -> int:
        return len(self.keypoints2d)

    @property
    def num_3d(self) -> int:
        return len(self.xyz3d)

    @property
    def num_gt(self) -> int:
        return len(self.gt_pairs)

    def subset(self, idx2d: np.ndarray, idx3d: np.ndarray) -> MatchingSample:
        """The sample restricted to (and reordered by) ``idx2d`` / ``idx3d``; GT remapped."""
        idx2d, idx3d = np.asarray(idx2d, np.int64), np.asarray(idx3d, np.int64)
        new2 = np.full(self.num_2d, -1, np.int64)
        new2[idx2d] = np.arange(len(idx2d))
        new3 = np.full(self.num_3d, -1, np.int64)
        new3[idx3d] = np.arange(len(idx3d))
        gt = np.stack([new3[self.gt_pairs[:, 0]], new2[self.gt_pairs[:, 1]]], axis=1)
        gt = gt[(gt >= 0).all(axis=1)]
        return replace(
            self,
            keypoints2d=self.keypoints2d[idx2d],
            bearings2d=self.bearings2d[idx2d],
            colors2d=self.colors2d[idx2d],
            bearings3d=self.bearings3d[idx3d],
            colors3d=self.colors3d[idx3d],
            xyz3d=self.xyz3d[idx3d],
            gt_pairs=gt[np.argsort(gt[:, 0], kind="stable")],
        )

    def equals(self, other: MatchingSample) -> bool:
        """Bitwise equality of every field (for reproducibility checks)."""
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.dtype != b.dtype or not np.array_equal(a, b):
                    return False
            elif isinstance(a, Rigid3d):
                if not (np.array_equal(a.rotation, b.rotation)
                        and np.array_equal(a.translation, b.translation)):
                    return False
            elif a != b:
                return False
        return True


def bearings_in_frame(cam_from_world: Rigid3d, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x/z, y/z) of world points in a camera frame, and whether each is in front (z > 0)."""
    points = cam_from_world.transform(np.asarray(xyz, np.float64).reshape(-1, 3))
    z = points[:, 2]
    valid = z > MIN_DEPTH
    safe = np.where(valid, z, 1.0)[:, None]
    return points[:, :2] / safe, valid


def pairs_from_bearings(
    bearings2d: np.ndarray, projected3d: np.ndarray, valid3d: np.ndarray, threshold: float
) -> np.ndarray:
    """Mutual-NN pairs (i3d, i2d) closer than ``threshold`` between valid projections and 2D."""
    valid_idx = np.flatnonzero(valid3d)
    i3, i2 = mutual_nearest_neighbours(
        np.asarray(projected3d, np.float64)[valid_idx], np.asarray(bearings2d, np.float64)
    )
    dist = np.linalg.norm(projected3d[valid_idx[i3]] - bearings2d[i2], axis=1)
    keep = dist < threshold
    pairs = np.stack([valid_idx[i3[keep]], i2[keep]], axis=1).astype(np.int64)
    return pairs[np.argsort(pairs[:, 0], kind="stable")].reshape(-1, 2)


def ground_truth_pairs(
    keypoints2d: np.ndarray,
    camera: Camera,
    cam_from_world: Rigid3d,
    xyz: np.ndarray,
    threshold: float = GT_THRESHOLD,
    normalized: bool = True,
) -> np.ndarray:
    """GT correspondences (i3d, i2d) by reprojection with the query GT pose (spec §1.6).

    Points are projected with the query pose; those with z <= 0 are invalid (the spec
    writes z >= 0, but z = 0 has no projection, so it is excluded too). With ``normalized``
    both sides are compared as undistorted normalised coordinates (the spec's K⁻¹ on both
    sides; identical for pinhole cameras) and ``threshold`` is in those units; otherwise in
    pixels, with distortion applied to the projections. Mutual nearest neighbours by
    KD-trees; pairs at distance < ``threshold`` are kept. Sorted by i3d.
    """
    keypoints2d = np.asarray(keypoints2d, np.float64).reshape(-1, 2)
    projected, valid = bearings_in_frame(cam_from_world, xyz)
    if normalized:
        return pairs_from_bearings(camera.bearings(keypoints2d), projected, valid, threshold)
    pixels = np.zeros_like(projected)
    if valid.any():
        points = np.c_[projected[valid], np.ones(valid.sum())]
        pixels[valid] = camera.project(points)
    return pairs_from_bearings(keypoints2d, pixels, valid, threshold)


def classifier_labels(
    candidates: np.ndarray,
    bearings2d: np.ndarray,
    xyz: np.ndarray,
    query_cam_from_world: Rigid3d,
    threshold: float = CLASSIFIER_THRESHOLD,
) -> np.ndarray:
    """Labels of candidate matches (i3d, i2d): GT-pose reprojection error < ``threshold`` in
    normalised coordinates (spec §3.1); points behind the query camera are negatives. The
    trainer labels the model's candidates with it at every step."""
    candidates = np.asarray(candidates, np.int64).reshape(-1, 2)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    projected, valid = bearings_in_frame(query_cam_from_world, xyz[candidates[:, 0]])
    err = np.linalg.norm(projected - np.asarray(bearings2d)[candidates[:, 1]], axis=1)
    return valid & (err < threshold)


def _floor(value: float) -> int:
    """floor() that is not thrown off by rounding (e.g. 3 · (1/3) / (2/3) must give 1)."""
    return int(math.floor(value + 1e-9))


def outlier_counts(
    n_inliers: int,
    n_out2d: int,
    n_out3d: int,
    rate: tuple[float, float] = (0.5, 0.5),
    npts: tuple[int, int] = (100, 1024),
) -> tuple[int, int, int] | None:
    """Counts (inliers, 2D outliers, 3D outliers) to draw, spec §1.7 steps 1–4; None = drop."""
    r_min, r_max = rate
    n_i, n_o2, n_o3 = n_inliers, n_out2d, n_out3d

    def _rate(n_o: int) -> float:
        return n_o / (n_i + n_o) if n_i + n_o else 0.0

    if r_min > 0 and min(_rate(n_o2), _rate(n_o3)) < r_min:  # 1. too few outliers
        n_i = _floor(min(n_o2, n_o3) * (1 - r_min) / r_min)
    if r_max < 1:  # 2. too many outliers
        n_o_max = _floor(n_i * r_max / (1 - r_max))
        n_o2, n_o3 = min(n_o2, n_o_max), min(n_o3, n_o_max)
    total = n_i + max(n_o2, n_o3)
    if total > npts[1]:  # 3. point cap, in integers so that the floor is exact
        n_i, n_o2, n_o3 = (n_i * npts[1]) // total, (n_o2 * npts[1]) // total, (
            n_o3 * npts[1]) // total
    if n_i + min(n_o2, n_o3) < npts[0]:  # 4. too small
        return None
    return n_i, n_o2, n_o3


def control_outliers(
    sample: MatchingSample,
    rate: tuple[float, float] = (0.5, 0.5),
    npts: tuple[int, int] = (100, 1024),
    rng: np.random.Generator | None = None,
) -> MatchingSample | None:
    """Outlier-rate control (spec §1.7): the sample with the drawn inliers and outliers on
    each side, both sides independently permuted; None when it is too small (dropped)."""
    rng = np.random.default_rng() if rng is None else rng
    gt = sample.gt_pairs
    out2 = np.setdiff1d(np.arange(sample.num_2d), gt[:, 1])
    out3 = np.setdiff1d(np.arange(sample.num_3d), gt[:, 0])
    counts = outlier_counts(len(gt), len(out2), len(out3), rate, npts)
    if counts is None:
        return None
    n_i, n_o2, n_o3 = counts
    inl = gt[rng.choice(len(gt), n_i, replace=False)]
    idx2 = np.concatenate([inl[:, 1], rng.choice(out2, n_o2, replace=False)])
    idx3 = np.concatenate([inl[:, 0], rng.choice(out3, n_o3, replace=False)])
    return sample.subset(idx2[rng.permutation(len(idx2))], idx3[rng.permutation(len(idx3))])


def config_record(config) -> dict:
    """A sample source's configuration as its caches record it: the extraction by the settings
    features files record (``ExtractConfig.settings``), so that options of other detectors do
    not change the record of a SIFT source."""
    record = asdict(config)
    if getattr(config, "extract", None) is not None:
        record["extract"] = config.extract.settings()
    return record


def item_rng(seed: int, *keys: int) -> np.random.Generator:
    """A generator that depends only on (seed, keys): reproducible per item and epoch."""
    return np.random.default_rng([int(seed), *(int(k) for k in keys)])


def maybe_control_outliers(
    sample: MatchingSample | None,
    rate: tuple[float, float] | None,
    npts: tuple[int, int],
    seed: int,
    *keys: int,
) -> MatchingSample | None:
    """:func:`control_outliers` drawing from ``item_rng(seed, *keys)``, or the sample
    unchanged when ``rate`` is None (no control)."""
    if sample is None or rate is None:
        return sample
    return control_outliers(sample, rate, npts, item_rng(seed, *keys))


def to_tensors(sample: MatchingSample) -> dict[str, torch.Tensor]:
    """Model inputs and targets of one sample as torch tensors.

    ``pts2d``/``pts3d`` (·, 2) and ``color2d``/``color3d`` (·, 3) in [-1, 1] (c/255·2−1, the
    DGC-GNN code, spec §1.3) are float32; ``mask`` (M+1, N+1) bool, the loss's own OT target
    (:func:`~dgcloc.model.losses.assignment_mask`); ``gt_pairs`` (G, 2) int64;
    ``xyz3d`` (M, 3), ``query_R`` (3, 3), ``query_t`` (3,) float64 for the classifier labels.
    """
    def colors(c: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(c.astype(np.float32) / 255.0 * 2.0 - 1.0)

    return {
        "pts2d": torch.from_numpy(sample.bearings2d.astype(np.float32)),
        "color2d": colors(sample.colors2d),
        "pts3d": torch.from_numpy(sample.bearings3d.astype(np.float32)),
        "color3d": colors(sample.colors3d),
        "mask": assignment_mask(torch.from_numpy(sample.gt_pairs), sample.num_3d, sample.num_2d),
        "gt_pairs": torch.from_numpy(sample.gt_pairs.copy()),
        "xyz3d": torch.from_numpy(sample.xyz3d.copy()),
        "query_R": torch.from_numpy(sample.query_cam_from_world.rotation.copy()),
        "query_t": torch.from_numpy(sample.query_cam_from_world.translation.copy()),
    }
