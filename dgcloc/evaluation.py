"""Pose and matching metrics under the two protocols that localization papers mix up.

* **hloc** (``hloc/pipelines/Cambridge/utils.py:evaluate``): translation error is the
  camera-centre distance; failed queries count as ∞ / 180° everywhere, so medians can be ∞.
* **gomatch** (``gomatch/utils/metrics.py``, reused by DGC-GNN): translation error is the
  distance between world→camera translation vectors; quantiles cover successful poses only,
  while recall is still divided by all queries.

Reporting both side by side keeps numbers comparable with either family of papers.
Thresholds are in scene units (metres for 7Scenes and Cambridge); the caller names them.
This module is pure numpy and does no I/O; it only warns through :mod:`dgcloc.log`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dgcloc.errors import DgclocError
from dgcloc.geometry import Rigid3d, camera_center, rotation_angle_deg
from dgcloc.io.plain_json import finite_or_none
from dgcloc.log import logger, plural

FORMAT = "dgcloc.evaluation/1"
QUANTILES = (0.25, 0.5, 0.75)
# The metric conventions every Evaluation is summarised under (its .hloc and .gomatch).
METRIC_PROTOCOLS = ("hloc", "gomatch")
FAILED_ROTATION_DEG = 180.0

NON_FINITE_NOTE = (
    "JSON has no inf/nan, so non-finite numbers are written as null. In per-query rows a "
    "null center_error means +inf and a null translation_error means undefined (failed "
    "query). In the hloc summary null means +inf (failures dominate); in the gomatch summary "
    "null means undefined (no successful query)."
)


@dataclass(frozen=True)
class RecallThreshold:
    """A pose counts as correct if both errors are strictly below these bounds."""

    translation: float
    rotation_deg: float

    def label(self, units: str) -> str:
        return f"({self.translation:g} {units}, {self.rotation_deg:g}°)"


DEFAULT_THRESHOLDS: tuple[RecallThreshold, ...] = tuple(
    RecallThreshold(t, r) for t, r in ((0.05, 5), (0.25, 2), (0.5, 5), (5.0, 10))
)

ThresholdsLike = Iterable[RecallThreshold | tuple[float, float]]


def parse_thresholds(texts: Sequence[str]) -> tuple[RecallThreshold, ...]:
    """Recall thresholds written ``T,R`` (translation in scene units, degrees), as the
    command line takes them; none given: the defaults."""
    if not texts:
        return DEFAULT_THRESHOLDS
    try:
        pairs = [tuple(float(v) for v in text.split(",")) for text in texts]
        if any(len(t) != 2 or not all(0 < v < math.inf for v in t) for t in pairs):
            raise ValueError
    except ValueError:
        raise DgclocError("--threshold must be 'T,R' with positive numbers, like 0.25,2; "
                          f"got {' '.join(texts)}") from None
    return as_thresholds(pairs)


def as_thresholds(thresholds: ThresholdsLike) -> tuple[RecallThreshold, ...]:
    """Accept ``RecallThreshold`` objects or ``(translation, rotation_deg)`` pairs."""
    out = tuple(
        t if isinstance(t, RecallThreshold) else RecallThreshold(float(t[0]), float(t[1]))
        for t in thresholds
    )
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate recall thresholds in {out}")
    return out


@dataclass(frozen=True)
class QueryError:
    """Errors of one query under both protocols.

    ``center_error`` = ‖C_est − C_gt‖ (hloc); ``translation_error`` = ‖t_est − t_gt‖ of
    the world→camera translations (GoMatch/DGC-GNN). A failed query has
    ``center_error = inf``, ``rotation_deg = 180`` (hloc convention) and
    ``translation_error = nan`` (GoMatch leaves it out).
    """

    name: str
    localized: bool
    rotation_deg: float
    center_error: float
    translation_error: float

    @classmethod
    def failed(cls, name: str) -> QueryError:
        return cls(name, False, FAILED_ROTATION_DEG, math.inf, math.nan)

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "localized": self.localized,
            "rotation_deg": finite_or_none(self.rotation_deg),
            "center_error": finite_or_none(self.center_error),
            "translation_error": finite_or_none(self.translation_error),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> QueryError:
        return cls(
            name=str(d["name"]),
            localized=bool(d["localized"]),
            rotation_deg=_float_or(d["rotation_deg"], math.nan),
            center_error=_float_or(d["center_error"], math.inf),
            translation_error=_float_or(d["translation_error"], math.nan),
        )


def _is_valid_pose(pose: Rigid3d) -> bool:
    return bool(np.all(np.isfinite(pose.rotation)) and np.all(np.isfinite(pose.translation)))


def pose_error(
    name: str, cam_from_world_est: Rigid3d | None, cam_from_world_gt: Rigid3d
) -> QueryError:
    """Errors of one estimate; ``None`` or a non-finite pose (PnP gave NaN) is a failure."""
    if cam_from_world_est is None or not _is_valid_pose(cam_from_world_est):
        return QueryError.failed(name)
    center = float(
        np.linalg.norm(camera_center(cam_from_world_est) - camera_center(cam_from_world_gt))
    )
    translation = float(
        np.linalg.norm(cam_from_world_est.translation - cam_from_world_gt.translation)
    )
    rotation = rotation_angle_deg(cam_from_world_gt, cam_from_world_est)
    return QueryError(name, True, rotation, center, translation)


def quantile_linear(values: Sequence[float], q: float) -> float:
    """``torch.quantile``/numpy 'linear' quantile that also accepts +inf.

    numpy computes ``a + (b - a) * g``, which yields nan for inf - inf or inf * 0; here
    an exact position or equal neighbours return the value itself, so a median over
    failures is +inf as in hloc. Empty input gives nan.
    """
    v = np.sort(np.asarray(values, dtype=np.float64))
    if v.size == 0:
        return math.nan
    pos = q * (v.size - 1)
    lo, hi = math.floor(pos), math.ceil(pos)
    frac = pos - lo
    if frac == 0.0 or v[lo] == v[hi]:
        return float(v[lo])
    return float(v[lo] + frac * (v[hi] - v[lo]))


@dataclass
class ProtocolSummary:
    """Aggregates of one protocol; recall is a fraction of *all* queries in both."""

    name: str
    median_translation: float
    median_rotation_deg: float
    translation_quantiles: tuple[float, float, float]
    rotation_quantiles: tuple[float, float, float]
    recall: dict[RecallThreshold, float]
    n_queries: int
    n_localized: int

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "median_translation": finite_or_none(self.median_translation),
            "median_rotation_deg": finite_or_none(self.median_rotation_deg),
            "quantiles": list(QUANTILES),
            "translation_quantiles": [finite_or_none(x) for x in self.translation_quantiles],
            "rotation_quantiles": [finite_or_none(x) for x in self.rotation_quantiles],
            "recall": [
                {"translation": t.translation, "rotation_deg": t.rotation_deg, "recall": r}
                for t, r in self.recall.items()
            ],
            "n_queries": self.n_queries,
            "n_localized": self.n_localized,
        }


def _summarize(
    name: str,
    translations: np.ndarray,
    rotations: np.ndarray,
    thresholds: tuple[RecallThreshold, ...],
    n_queries: int,
    n_localized: int,
) -> ProtocolSummary:
    t_q = tuple(quantile_linear(translations, q) for q in QUANTILES)
    r_q = tuple(quantile_linear(rotations, q) for q in QUANTILES)
    recall = {
        th: (
            float(np.sum((translations < th.translation) & (rotations < th.rotation_deg)))
            / n_queries
            if n_queries
            else math.nan
        )
        for th in thresholds
    }
    return ProtocolSummary(name, t_q[1], r_q[1], t_q, r_q, recall, n_queries, n_localized)


def summarize_hloc(
    queries: Sequence[QueryError], thresholds: ThresholdsLike = DEFAULT_THRESHOLDS
) -> ProtocolSummary:
    """Centre errors over all queries, failures as ∞ / 180°."""
    t = np.array([q.center_error if q.localized else math.inf for q in queries], dtype=float)
    r = np.array(
        [q.rotation_deg if q.localized else FAILED_ROTATION_DEG for q in queries], dtype=float
    )
    n_loc = sum(q.localized for q in queries)
    return _summarize("hloc", t, r, as_thresholds(thresholds), len(queries), n_loc)


def summarize_gomatch(
    queries: Sequence[QueryError], thresholds: ThresholdsLike = DEFAULT_THRESHOLDS
) -> ProtocolSummary:
    """Translation-vector errors over successful queries; recall still divided by all."""
    ok = [q for q in queries if q.localized]
    t = np.array([q.translation_error for q in ok], dtype=float)
    r = np.array([q.rotation_deg for q in ok], dtype=float)
    return _summarize("gomatch", t, r, as_thresholds(thresholds), len(queries), len(ok))


@dataclass
class Evaluation:
    """Per-query errors plus both protocol summaries, which are derived from them."""

    queries: list[QueryError]
    hloc: ProtocolSummary
    gomatch: ProtocolSummary
    thresholds: tuple[RecallThreshold, ...]

    @classmethod
    def from_queries(
        cls, queries: Sequence[QueryError], thresholds: ThresholdsLike = DEFAULT_THRESHOLDS
    ) -> Evaluation:
        th = as_thresholds(thresholds)
        queries = list(queries)
        return cls(queries, summarize_hloc(queries, th), summarize_gomatch(queries, th), th)

    def summary(self, protocol: str) -> ProtocolSummary:
        if protocol not in METRIC_PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}, expected one of "
                             f"{METRIC_PROTOCOLS}")
        return self.hloc if protocol == "hloc" else self.gomatch

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dict (strict JSON: non-finite numbers become null, see ``non_finite``)."""
        return {
            "format": FORMAT,
            "non_finite": NON_FINITE_NOTE,
            "thresholds": [
                {"translation": t.translation, "rotation_deg": t.rotation_deg}
                for t in self.thresholds
            ],
            "hloc": self.hloc.to_dict(),
            "gomatch": self.gomatch.to_dict(),
            "queries": [q.to_dict() for q in self.queries],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> Evaluation:
        """Rebuild from :meth:`to_dict` output; extra keys (e.g. a report's) are ignored.

        The summaries are recomputed from the per-query rows: a null in a summary cannot
        tell inf from nan, but the row conventions can, so the round trip is exact.
        """
        if not isinstance(d, Mapping) or d.get("format") != FORMAT:
            found = d.get("format") if isinstance(d, Mapping) else None
            what = "no format" if found is None else f"format {str(found)!r}"
            raise DgclocError(f"not a {FORMAT} record ({what})")
        try:
            thresholds = [
                (float(t["translation"]), float(t["rotation_deg"])) for t in d["thresholds"]
            ]
            queries = [QueryError.from_dict(q) for q in d["queries"]]
        except KeyError as e:
            raise DgclocError(f"incomplete {FORMAT} record (no {e.args[0]!r} entry)") from None
        except (TypeError, ValueError):
            raise DgclocError(
                f"broken {FORMAT} record (a threshold or query row has a wrong value)"
            ) from None
        return cls.from_queries(queries, thresholds)


def evaluate_poses(
    estimates: Mapping[str, Rigid3d | None],
    ground_truth: Mapping[str, Rigid3d],
    query_names: Sequence[str] | None = None,
    thresholds: ThresholdsLike = DEFAULT_THRESHOLDS,
    *,
    gt_path: Path | str | None = None,
) -> Evaluation:
    """Evaluate ``cam_from_world`` estimates against ground truth under both protocols.

    ``query_names`` defaults to the sorted ground-truth names (the test list). A query
    absent from ``estimates`` failed, as in hloc. Estimates without ground truth are left
    out with a warning (see :func:`check_estimate_names`); ``gt_path`` names the
    ground-truth file in errors.
    """
    names = sorted(ground_truth) if query_names is None else list(query_names)
    if not names:
        raise DgclocError("no queries to evaluate", gt_path)
    dupes = sorted(n for n, c in Counter(names).items() if c > 1)
    if dupes:
        shown = ", ".join(repr(n) for n in dupes[:5])
        raise DgclocError(f"duplicate query names: {shown}{', ...' if len(dupes) > 5 else ''}")
    check_gt_coverage(names, ground_truth, gt_path)
    check_estimate_names(estimates, ground_truth, gt_path)
    queries = [pose_error(n, estimates.get(n), ground_truth[n]) for n in names]
    return Evaluation.from_queries(queries, thresholds)


def check_gt_coverage(
    queries: Iterable[str], gt: Mapping[str, object], gt_path: Path | str | None = None
) -> None:
    """Fail before any work if a query has no ground-truth pose: it could only count as a
    failure, and usually means the query list and the ground truth name images differently."""
    names = list(dict.fromkeys(queries))
    missing = [n for n in names if n not in gt]
    if not missing:
        return
    if len(names) == 1:
        what = f"query {missing[0]!r} has no ground-truth pose"
    elif len(missing) == len(names):
        what = f"none of the {len(names)} queries has a ground-truth pose, e.g. {missing[0]!r}"
    else:
        verb = "has" if len(missing) == 1 else "have"
        what = (
            f"{len(missing)} of {len(names)} queries {verb} no ground-truth pose, "
            f"e.g. {missing[0]!r}"
        )
    raise DgclocError(
        f"{what}; check that the query list and the ground truth use the same image names",
        gt_path,
    )


def check_estimate_names(
    estimates: Iterable[str], gt: Mapping[str, object], gt_path: Path | str | None = None
) -> None:
    """Warn about estimated poses the ground truth does not name (they cannot be scored);
    if it names none of them, the two files belong to different scenes or naming schemes."""
    names = list(dict.fromkeys(estimates))
    unknown = [n for n in names if n not in gt]
    if not unknown:
        return
    hint = "check that the poses and the ground truth use the same image names"
    if len(unknown) == len(names):
        what = (
            f"the only estimated pose, {unknown[0]!r}, is not in the ground truth"
            if len(names) == 1
            else f"none of the {len(names)} estimated poses is in the ground truth, "
            f"e.g. {unknown[0]!r}"
        )
        raise DgclocError(f"{what}; {hint}", gt_path)
    verb = "has" if len(unknown) == 1 else "have"
    where = f" in {gt_path}" if gt_path is not None else ""
    logger.warning(
        f"{len(unknown)} of {len(names)} estimated poses {verb} no ground-truth pose{where} "
        f"and {'is' if len(unknown) == 1 else 'are'} not evaluated, e.g. {unknown[0]!r}; "
        f"{hint}"
    )


def gt_reprojection_error(cam_from_world: Rigid3d, camera, keypoints: np.ndarray,
                          xyz: np.ndarray) -> float:
    """Mean pixel distance between the ground-truth matches' keypoints and their 3D points
    projected with an estimated pose (spec §4); ∞ with no match or a point behind the camera."""
    if len(keypoints) == 0:
        return math.inf
    cam = cam_from_world.transform(xyz)
    if not np.all(cam[:, 2] > 0):
        return math.inf
    return float(np.linalg.norm(camera.project(cam) - keypoints, axis=1).mean())


def reprojection_auc(
    errors: Sequence[float], thresholds: Sequence[float] = (1, 5, 10)
) -> dict[float, float]:
    """AUC (×100) of the recall-vs-error curve up to each threshold, as DGC-GNN computes it.

    Sort the errors, prepend (0, 0), recall after the i-th query is i/Q; cut the curve at τ
    (points with error < τ, numpy searchsorted 'left') and append (τ, last recall);
    trapezoid area / τ. nan errors count as failures (∞). No errors gives 0.
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    e = np.sort(np.where(np.isnan(e), np.inf, e))
    if e.size == 0:
        return {float(t): 0.0 for t in thresholds}
    recall = np.r_[0.0, np.arange(1, e.size + 1) / e.size]
    e = np.r_[0.0, e]
    out: dict[float, float] = {}
    for tau in thresholds:
        tau = float(tau)
        if tau <= 0:
            raise ValueError(f"AUC threshold must be positive, got {tau}")
        last = int(np.searchsorted(e, tau, side="left"))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], tau]
        area = float(np.sum((x[1:] - x[:-1]) * (r[1:] + r[:-1]) / 2.0))
        out[tau] = 100.0 * area / tau
    return out


def matching_precision(n_inliers: Sequence[int], n_matches: Sequence[int]) -> float:
    """Matching precision P in percent: mean over queries of PnP inliers / final matches.

    The paper defines P = #inliers / #matches but the released code never computes it; we
    assume a per-query mean in which a failed query scores 0 (pass 0 inliers when PnP
    failed; no matches also gives 0), so P is comparable across methods that fail on
    different queries. Percent, like the paper's table (DGC-GNN P = 19.00). Empty gives nan.
    """
    inl = np.asarray(n_inliers, dtype=np.float64).ravel()
    mat = np.asarray(n_matches, dtype=np.float64).ravel()
    if inl.shape != mat.shape:
        raise ValueError(
            f"{plural(inl.size, 'inlier count')} for {plural(mat.size, 'match count')}"
        )
    if inl.size == 0:
        return math.nan
    if np.any(inl > mat) or np.any(inl < 0):
        raise ValueError("inlier counts must lie between 0 and the match count")
    ratio = np.divide(inl, mat, out=np.zeros_like(inl), where=mat > 0)
    return 100.0 * float(np.mean(ratio))


def _float_or(x: object, default: float) -> float:
    return default if x is None else float(x)
