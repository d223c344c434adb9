"""Pose verification: is a RANSAC pose supported well enough to be reported?

PnP-RANSAC returns *a* pose whenever four matches agree, and on hard queries those four may be
outliers that happen to be consistent: a confident wrong pose, worse for a user than a refusal.
A pose is accepted only when its support looks like that of a real match set:

* ``num_inliers`` — wrong poses from chance consistency have few;
* ``inlier_ratio`` — inliers over matches;
* ``coverage`` — the fraction of the cells of a grid over the query image that hold an
  inlier keypoint: a correct pose is supported across the image, a chance one by a cluster;
* ``support_images`` — how many retrieved database images see at least
  ``SUPPORT_MIN_POINTS`` inlier points: independent views that agree on the pose (with
  merge-after-match every retrieved image usually does, so the default does not test it);
* ``rival_inliers`` — the inliers of the best *other* pose: RANSAC run again on the matches
  that are not inliers of the first. A chance pose has a rival about as strong as itself (the
  outliers hold many such poses); a real one stands out. ``rival_ratio`` =
  rival_inliers / num_inliers;
* ``solver_apart`` — how far the other PnP solver (pycolmap's LO-RANSAC for OpenCV's, and the
  reverse) puts the camera on the same matches, as a fraction of the median distance from the
  camera to its inlier points. Two robust estimators that disagree say that the matches do not
  pin the pose down: the near misses of the dense captures (5-8 % of the depth off with 60-170
  inliers and weak rivals) are poses the two solvers put 1-6 % apart, where right poses agree
  to 0.02 % (median).

Every rule stands on a :data:`FLOOR` that all matchers share, set before any tuning, so that
no matcher accepts a pose of a handful of inliers whose rival is as strong. Above it the
defaults depend on the matcher, because their wrong poses differ: DGC-GNN's come with dozens of
consistent inliers, SIFT's with a handful. Each was chosen on the localization benchmark's
validation scenes only, by leave-one-scene-out, with a margin: the rule must stay clean when
every threshold moves 20 % toward loose (:data:`DEFAULTS`, docs/localization_benchmark.md). A
matcher that made no wrong pose there gets the floor.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING

from .options import COUNT, UNIT_INTERVAL, Bounds, bounded, check_fields

if TYPE_CHECKING:
    import numpy as np

SUPPORT_MIN_POINTS = 3


@dataclass(frozen=True)
class VerifyConfig:
    """Acceptance thresholds; ``enabled=False`` accepts every estimated pose (hloc-style)."""

    enabled: bool = True
    # The class defaults are the strict rule for a matcher without a tuned one (DEFAULTS).
    min_inliers: int = bounded(60, COUNT, "--min-inliers")
    min_inlier_ratio: float = bounded(0.0, UNIT_INTERVAL, "--min-inlier-ratio")
    min_coverage: float = bounded(0.2, UNIT_INTERVAL, "--min-coverage")
    min_support_images: int = bounded(1, COUNT, "--min-support-images")
    max_rival_ratio: float = bounded(0.5, UNIT_INTERVAL, "--max-rival-ratio")
    # the other solver's camera centre, as a fraction of the inlier depth (None: not tested)
    max_solver_apart: float | None = bounded(None, Bounds(low=0), "--max-solver-apart")
    grid: int = bounded(8, COUNT)

    def __post_init__(self) -> None:
        check_fields(self)

    def at_least(self, other: VerifyConfig) -> VerifyConfig:
        """This rule, made at least as strict as ``other`` in every threshold."""
        return replace(
            self,
            min_inliers=max(self.min_inliers, other.min_inliers),
            min_inlier_ratio=max(self.min_inlier_ratio, other.min_inlier_ratio),
            min_coverage=max(self.min_coverage, other.min_coverage),
            min_support_images=max(self.min_support_images, other.min_support_images),
            max_rival_ratio=min(self.max_rival_ratio, other.max_rival_ratio),
            max_solver_apart=min((v for v in (self.max_solver_apart, other.max_solver_apart)
                                  if v is not None), default=None),
        )

    def loosened(self, fraction: float) -> VerifyConfig:
        """Every threshold moved ``fraction`` toward loose: the margin a chosen rule must keep
        (inlier counts round down, the rival ratio is capped at 1)."""
        return replace(
            self,
            min_inliers=max(1, int(self.min_inliers * (1 - fraction))),
            min_inlier_ratio=self.min_inlier_ratio * (1 - fraction),
            min_coverage=self.min_coverage * (1 - fraction),
            max_rival_ratio=min(1.0, self.max_rival_ratio * (1 + fraction)),
            max_solver_apart=None if self.max_solver_apart is None
            else self.max_solver_apart * (1 + fraction),
        )


# The floor of every matcher's default, set a priori and not tuned: three minimal samples of
# inliers (COLMAP registers no image under 30 when mapping) and no rival pose with more than
# 0.8 of the inliers, which a chance pose among outliers has (docs/localization_benchmark.md).
FLOOR = VerifyConfig(min_inliers=12, min_coverage=0.0, max_rival_ratio=0.8)


# Per matcher, chosen on the localization benchmark's seven validation scenes (both solvers;
# pipelines/localization_benchmark/tune_verification.py, docs/localization_benchmark.md
# "Verification with a margin"): the grid rule (inliers x coverage x rival ratio x how far
# apart the two PnP solvers put the camera) with the most recall at (1 %, 2°) that accepts no
# wrong pose and stays clean with every threshold 20 % looser; leave-one-scene-out finds no
# false accept for any of them. The solvers' agreement is what refuses the dense captures'
# near misses (5-8 % of the depth off, 60-170 inliers, weak rivals), which before it only
# 300 inliers and a rival ratio of 0.2 refused. Not re-tuned, raised to the floor and given
# the tuned rules' agreement threshold (2 %): weights adapted to the map (their wrong poses had
# rival ratios of 0.48 or more; docs/model_card.md "Scene adaptation") and DGC-GNN on XFeat
# keypoints (rivals above 0.3).
DEFAULTS: dict[str, VerifyConfig] = {
    "dgcgnn": VerifyConfig(min_inliers=40, min_coverage=0.1, max_rival_ratio=0.7,
                           max_solver_apart=0.02),
    "sift-nn": VerifyConfig(min_inliers=25, min_coverage=0.15, max_rival_ratio=0.4,
                            max_solver_apart=0.02),
    "lighterglue": VerifyConfig(min_inliers=50, min_coverage=0.15, max_rival_ratio=0.4,
                                max_solver_apart=0.05),
    "xfeat-nn": VerifyConfig(min_inliers=80, min_coverage=0.2, max_rival_ratio=0.3,
                             max_solver_apart=0.02),
    "dgcgnn+adapt": VerifyConfig(min_inliers=12, min_coverage=0.0, max_rival_ratio=0.4,
                                 max_solver_apart=0.02),
    "dgcgnn@xfeat": VerifyConfig(min_inliers=12, min_coverage=0.0, max_rival_ratio=0.3,
                                 max_solver_apart=0.02),
}


ADAPTED = "+adapt"  # benchmark labels of scene-adapted weights: dgcgnn+adapt5min, …


def rule_family(matcher: str, adapted: bool = False, detector: str | None = None) -> str:
    """The key of :data:`DEFAULTS` a matcher's poses verify with: ``dgcgnn+adapt`` for weights
    adapted to the map (``adapted``, or a benchmark label such as ``dgcgnn+adapt5min``), whose
    wrong poses carry more inliers than the shipped weights' (docs/model_card.md);
    ``dgcgnn@xfeat`` for a descriptor-free matcher on keypoints other than SIFT (``detector``,
    or a benchmark label such as ``dgcgnn@xfeat``), whose wrong poses differ too."""
    base = matcher.split("+")[0]
    if adapted or ADAPTED in matcher:
        return base.split("@")[0] + ADAPTED
    if detector is not None and "@" not in base and detector != _native_detector(base):
        return f"{base}@{detector}"
    return base


def _native_detector(matcher: str) -> str:
    from . import matchers
    from .errors import DgclocError

    try:
        return matchers.native_detector(matcher)
    except DgclocError:  # an unknown matcher gets the strict rule anyway
        return "sift"


def default_for(matcher: str, adapted: bool = False, detector: str | None = None) -> VerifyConfig:
    """The verification rule of a matcher on ``detector``'s keypoints (default: its own; the
    strict class default for a combination not tuned), never looser than :data:`FLOOR`."""
    return DEFAULTS.get(rule_family(matcher, adapted, detector), VerifyConfig()).at_least(FLOOR)


@dataclass(frozen=True)
class Verification:
    """The support of one estimated pose."""

    num_inliers: int
    inlier_ratio: float
    coverage: float
    support_images: int
    rival_inliers: int = 0
    # ∞ (None in JSON): the other solver found no pose; 0.0 in records made before the test
    solver_apart: float | None = 0.0

    def __post_init__(self) -> None:
        if self.solver_apart is None:
            object.__setattr__(self, "solver_apart", math.inf)

    @property
    def rival_ratio(self) -> float:
        return self.rival_inliers / max(self.num_inliers, 1)

    def failures(self, conf: VerifyConfig) -> list[str]:
        """Why the pose fails ``conf`` (empty: accepted)."""
        tests = (
            (self.num_inliers, conf.min_inliers, "inliers", "d"),
            (self.inlier_ratio, conf.min_inlier_ratio, "inlier ratio", ".2f"),
            (self.coverage, conf.min_coverage, "image coverage", ".2f"),
            (self.support_images, conf.min_support_images, "supporting db images", "d"),
        )
        reasons = [f"{name} {value:{fmt}} < {low:{fmt}}" for value, low, name, fmt in tests
                   if value < low]
        if self.rival_ratio > conf.max_rival_ratio:
            reasons.append(f"a rival pose has {self.rival_inliers} inliers "
                           f"({self.rival_ratio:.2f} > {conf.max_rival_ratio:.2f} of this one's)")
        if conf.max_solver_apart is not None and self.solver_apart > conf.max_solver_apart:
            reasons.append(f"the other PnP solver puts the camera {self.solver_apart:.1%} of the "
                           f"inlier depth away (> {conf.max_solver_apart:.1%})")
        return reasons

    def to_dict(self) -> dict:
        """Plain JSON (no Infinity): an unmeasurable agreement is None."""
        d = asdict(self)
        d["solver_apart"] = d["solver_apart"] if math.isfinite(d["solver_apart"]) else None
        return d


def coverage(keypoints: np.ndarray, image_size: tuple[int, int], grid: int = 8) -> float:
    """Fraction of a ``grid`` x ``grid`` partition of the image holding at least one point."""
    import numpy as np  # here: `dgcloc --help` reads the rules without numpy

    if len(keypoints) == 0:
        return 0.0
    width, height = image_size
    cols = np.clip((keypoints[:, 0] / width * grid).astype(int), 0, grid - 1)
    rows = np.clip((keypoints[:, 1] / height * grid).astype(int), 0, grid - 1)
    return len(np.unique(rows * grid + cols)) / grid**2


def support_images(inlier_points: np.ndarray, track_offsets: np.ndarray,
                   track_image: np.ndarray, db_images: np.ndarray) -> int:
    """Retrieved db images (indices ``db_images`` into the map) that see at least
    ``SUPPORT_MIN_POINTS`` of the inlier points (map point indices)."""
    import numpy as np  # here: `dgcloc --help` reads the rules without numpy

    if len(inlier_points) == 0 or len(db_images) == 0:
        return 0
    starts, ends = track_offsets[inlier_points], track_offsets[inlier_points + 1]
    lengths = ends - starts
    entries = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(lengths.sum())
    counts = np.bincount(track_image[entries], minlength=int(track_image.max(initial=0)) + 1)
    db = db_images[db_images < len(counts)]
    return int(np.sum(counts[db] >= SUPPORT_MIN_POINTS))


def verify(keypoints: np.ndarray, inlier_mask: np.ndarray, image_size: tuple[int, int],
           num_support_images: int, grid: int = 8, rival_inliers: int = 0,
           solver_apart: float = 0.0) -> Verification:
    """The :class:`Verification` of a pose from its matched keypoints and inlier mask."""
    import numpy as np  # here: `dgcloc --help` reads the rules without numpy

    n = len(inlier_mask)
    inliers = int(np.sum(inlier_mask))
    return Verification(
        num_inliers=inliers,
        inlier_ratio=inliers / n if n else 0.0,
        coverage=coverage(np.asarray(keypoints)[np.asarray(inlier_mask, bool)], image_size, grid),
        support_images=num_support_images,
        rival_inliers=rival_inliers,
        solver_apart=solver_apart,
    )


def solver_apart(cam_from_world, other_cam_from_world, inlier_xyz: np.ndarray) -> float:
    """The distance between two estimates' camera centres as a fraction of the median distance
    from the first to its inlier points (∞ when the other estimate is missing)."""
    import numpy as np  # here: `dgcloc --help` reads the rules without numpy

    from .geometry import camera_center

    if other_cam_from_world is None or len(inlier_xyz) == 0:
        return math.inf
    center = camera_center(cam_from_world)
    depth = float(np.median(np.linalg.norm(np.asarray(inlier_xyz) - center, axis=1)))
    apart = float(np.linalg.norm(camera_center(other_cam_from_world) - center))
    return apart / depth if depth > 0 else math.inf
