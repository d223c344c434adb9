"""The 2D-3D matching benchmark (spec §4): matches → PnP → reprojection AUC, precision, poses.

Each sample is one query against one db image's points (SfM-derived, RGB-D or synthetic;
see :mod:`dgcloc.training`). A matcher is any function sample → (L, 2) pairs (i3d, i2d).
The Oracle uses the ground-truth pairs, so its AUC bounds every matcher's. Precision P is
the mean over queries of RANSAC inliers / matches (failed queries count 0), the paper's
definition, which its released code does not compute.

``k`` is the paper's retrieval setting: k = 1 evaluates every sample (one db image) alone,
as in its MegaDepth table; k > 1 groups the samples of a query (names ``scene:query:db``,
built with ``dgcloc train-data --db-per-query k``) and localizes it once from the matches of
its first k db images, matched one db image at a time and merged after matching (spec §1.4,
the localization protocol; the paper does not say which mode its k = 10 numbers used).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .evaluation import (
    gt_reprojection_error,
    matching_precision,
    quantile_linear,
    reprojection_auc,
)
from .geometry import rotation_angle_deg
from .io.atomic import atomic_path, write_text_atomic
from .model.config import MATCH_THRESHOLD
from .pnp import PnPConfig, estimate_pose
from .pnp import confs as pnp_confs
from .training.samples import MatchingSample, control_outliers, item_rng, to_tensors

MatchFn = Callable[[MatchingSample], np.ndarray]
AUC_THRESHOLDS = (1, 5, 10)
SWEEP_RATES = (1.0, 0.75, 0.5, 0.25, 0.0)


@dataclass
class MatchingResult:
    """Per-benchmark summary of one matcher."""

    name: str
    n_samples: int
    auc: dict[float, float]
    precision: float
    rotation_quantiles: tuple[float, float, float]
    translation_quantiles: tuple[float, float, float]
    mean_matches: float
    k: int = 1  # db images per query (samples merged after matching)

    def to_dict(self) -> dict:
        def clean(x):
            return x if isinstance(x, float) and math.isfinite(x) else None

        return {
            "name": self.name, "n_samples": self.n_samples,
            "auc": {f"@{int(k)}px": clean(v) for k, v in self.auc.items()},
            "precision": clean(self.precision),
            "rotation_quantiles_deg": [clean(v) for v in self.rotation_quantiles],
            "translation_quantiles": [clean(v) for v in self.translation_quantiles],
            "mean_matches": clean(self.mean_matches),
            "k": self.k,
        }


def oracle(sample: MatchingSample) -> np.ndarray:
    return sample.gt_pairs


def dgcgnn(
    model: torch.nn.Module, bf16: bool = False, match_threshold: float = MATCH_THRESHOLD
) -> MatchFn:
    """Matches of the model's classifier: candidates with probability above ``match_threshold``."""
    device = next(model.parameters()).device

    @torch.inference_mode()
    def match(sample: MatchingSample) -> np.ndarray:
        t = to_tensors(sample)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            inputs = (t[k].to(device) for k in ("pts2d", "color2d", "pts3d", "color3d"))
            out = model(*inputs, match_threshold=match_threshold)
        return out["matches"].cpu().numpy().reshape(-1, 2)

    return match


def query_groups(names: Sequence[str], k: int) -> list[list[int]]:
    """Sample indices per query (first appearance order), at most ``k`` each; k = 1 keeps
    every sample on its own."""
    if k < 1:
        raise ValueError(f"k must be ≥ 1, got {k}")
    if k == 1:
        return [[i] for i in range(len(names))]
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(names):
        members = groups.setdefault(name.rsplit(":", 1)[0], [])
        if len(members) < k:
            members.append(i)
    return list(groups.values())


def evaluate(
    name: str,
    samples: Sequence[MatchingSample | None],
    match_fn: MatchFn,
    pnp: PnPConfig | None = None,
    groups: Sequence[Sequence[int]] | None = None,
) -> MatchingResult:
    """Run one matcher on every query; ``groups`` lists the sample indices of each query
    (default: every sample alone, k = 1). Dropped samples (None) contribute nothing; a query
    with none left counts as a failure."""
    pnp = pnp or pnp_confs["dgcgnn"]
    groups = groups if groups is not None else [[i] for i in range(len(samples))]
    errors, inliers, matches, rot, trans = [], [], [], [], []
    for members in groups:
        group = [samples[i] for i in members if samples[i] is not None]
        if not group:
            errors.append(math.inf)
            inliers.append(0)
            matches.append(0)
            continue
        first = group[0]
        found = [np.asarray(match_fn(s), np.int64).reshape(-1, 2) for s in group]
        kp = np.concatenate([s.keypoints2d[p[:, 1]] for s, p in zip(group, found, strict=True)])
        xyz = np.concatenate([s.xyz3d[p[:, 0]] for s, p in zip(group, found, strict=True)])
        res = estimate_pose(first.name, kp, xyz, first.query_camera, pnp)
        inliers.append(res.num_inliers)
        matches.append(len(kp))
        err = math.inf
        if res.success:
            gt = first.query_cam_from_world
            rot.append(rotation_angle_deg(res.cam_from_world, gt))
            trans.append(float(np.linalg.norm(res.cam_from_world.translation - gt.translation)))
            err = gt_reprojection_error(
                res.cam_from_world, first.query_camera,
                np.concatenate([s.keypoints2d[s.gt_pairs[:, 1]] for s in group]),
                np.concatenate([s.xyz3d[s.gt_pairs[:, 0]] for s in group]))
        errors.append(err)

    def quantiles(v):
        return tuple(quantile_linear(v, q) for q in (0.25, 0.5, 0.75)) if v else (math.nan,) * 3

    return MatchingResult(
        name=name, n_samples=len(errors), auc=reprojection_auc(errors, AUC_THRESHOLDS),
        precision=matching_precision(inliers, matches), rotation_quantiles=quantiles(rot),
        translation_quantiles=quantiles(trans),
        mean_matches=float(np.mean(matches)) if matches else 0.0,
        k=max((len(g) for g in groups), default=1),
    )


def with_outlier_rate(samples: Iterable[MatchingSample], rate: float, seed: int = 0
                      ) -> list[MatchingSample | None]:
    """Samples with at most ``rate`` outliers on each side (spec §1.7, npts [10, 1024])."""
    return [control_outliers(s, (0.0, rate), (10, 1024), item_rng(seed, i))
            for i, s in enumerate(samples)]


def outlier_sweep(samples: Sequence[MatchingSample], matchers: Mapping[str, MatchFn],
                  rates: Sequence[float] = SWEEP_RATES, seed: int = 0,
                  groups: Sequence[Sequence[int]] | None = None,
                  ) -> dict[str, dict[float, MatchingResult]]:
    """:func:`evaluate` at each maximum outlier rate; ``groups`` as there (default k = 1)."""
    out: dict[str, dict[float, MatchingResult]] = {name: {} for name in matchers}
    for rate in rates:
        controlled = with_outlier_rate(samples, rate, seed)
        for name, fn in matchers.items():
            out[name][rate] = evaluate(name, controlled, fn, groups=groups)
    return out


def markdown_table(results: Sequence[MatchingResult]) -> str:
    def f(x, digits=2):
        return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"

    lines = ["| method | AUC @1 / 5 / 10 px | P (%) | R quantiles 25/50/75 (°) | "
             "t quantiles 25/50/75 | matches | k | queries |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        auc = " / ".join(f(r.auc[t]) for t in AUC_THRESHOLDS)
        rq = " / ".join(f(v) for v in r.rotation_quantiles)
        tq = " / ".join(f(v, 3) for v in r.translation_quantiles)
        lines.append(f"| {r.name} | {auc} | {f(r.precision)} | {rq} | {tq} | "
                     f"{f(r.mean_matches, 0)} | {r.k} | {r.n_samples} |")
    return "\n".join(lines)


def plot_sweep(sweep: Mapping[str, Mapping[float, MatchingResult]], path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.subplots()
    for name, by_rate in sweep.items():
        rates = sorted(by_rate)
        for t, style in zip(AUC_THRESHOLDS, ("-", "--", ":"), strict=True):
            ax.plot(rates, [by_rate[r].auc[t] for r in rates], style, marker="o",
                    label=f"{name} AUC@{t}px")
    ax.set_xlabel("maximum outlier ratio per side")
    ax.set_ylabel("reprojection AUC (%)")
    ax.set_title("outlier sensitivity")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def write_results(out_dir: Path, results: Sequence[MatchingResult],
                  sweep: Mapping[str, Mapping[float, MatchingResult]] | None = None) -> dict:
    out_dir = Path(out_dir)
    record = {"results": [r.to_dict() for r in results]}
    md = ["# 2D-3D matching benchmark", "", markdown_table(results), ""]
    if sweep:
        record["outlier_sweep"] = {n: {str(k): v.to_dict() for k, v in by.items()}
                                   for n, by in sweep.items()}
        plot_sweep(sweep, out_dir / "outlier_sweep.png")
        md += ["## Outlier sensitivity", "", "![outlier sweep](outlier_sweep.png)", ""]
    write_text_atomic(out_dir / "matching.json", json.dumps(record, indent=2))
    write_text_atomic(out_dir / "matching.md", "\n".join(md))
    return record
