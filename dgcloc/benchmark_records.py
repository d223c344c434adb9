"""The localization benchmark's records and their scoring.

Each matcher × solver run records every query's errors (relative to the scene depth) and its
verification support, *not* whether it was accepted, so any acceptance rule can be scored
afterwards (:func:`summarize`): recall, median errors, the precision of accepted poses and the
time per query.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .benchmark_scenes import SCENES
from .errors import DgclocError
from .io.atomic import write_text_atomic
from .io.plain_json import json_default
from .verification import Verification, VerifyConfig

THRESHOLDS = ((0.01, 2.0), (0.05, 10.0))  # (fraction of the scene depth, degrees)
PRECISION_THRESHOLD = THRESHOLDS[1]


@dataclass
class QueryRecord:
    """One query of one run: errors relative to the scene depth, verification, time."""

    name: str
    estimated: bool
    translation_rel: float  # camera-centre error / scene depth (inf when no estimate)
    rotation_deg: float
    verification: dict | None
    num_matches: int
    time_s: float  # matching and PnP of this query
    # the query's own feature extraction (its run's mean; None in records from before it was
    # measured); map building is offline and not counted
    extract_s: float | None = None
    # the map this query was localized against, as its matcher needs it: dgcloc's map file,
    # plus one descriptor per observation for the descriptor matchers (None in older records)
    map_mb: float | None = None


@dataclass
class RunRecord:
    """One matcher × solver on one scene (the queries of all its folds)."""

    scene: str
    split: str
    matcher: str
    solver: str
    depth: float
    queries: list[QueryRecord] = field(default_factory=list)


def merge_folds(records: Iterable[RunRecord]) -> list[RunRecord]:
    """One record per scene × matcher × solver, with the queries of every fold."""
    merged: dict[tuple, RunRecord] = {}
    splits = {s.name: s.split for s in SCENES}  # the registry is the one source of the split
    for r in records:
        key = (r.scene, r.matcher, r.solver)
        if key not in merged:
            merged[key] = RunRecord(r.scene, splits.get(r.scene, r.split), r.matcher, r.solver,
                                    r.depth, [])
        merged[key].queries += r.queries
    return list(merged.values())


def accepted(query: QueryRecord, verify: VerifyConfig) -> bool:
    """Whether ``verify`` accepts the query's estimate."""
    if not query.estimated or query.verification is None:
        return False
    if not verify.enabled:
        return True
    return not Verification(**query.verification).failures(verify)


def within(query: QueryRecord, threshold: tuple[float, float]) -> bool:
    return query.translation_rel < threshold[0] and query.rotation_deg < threshold[1]


def summarize(run: RunRecord, verify: VerifyConfig) -> dict:
    """Recall, median errors, accepted-pose precision and time of one run under ``verify``."""
    n = len(run.queries)
    pairs = [(q, accepted(q, verify)) for q in run.queries]
    ok = [q for q, keep in pairs if keep]
    rel = [q.translation_rel if keep else np.inf for q, keep in pairs]
    rot = [q.rotation_deg if keep else 180.0 for q, keep in pairs]
    good = [q for q in ok if within(q, PRECISION_THRESHOLD)]
    return {
        "scene": run.scene, "split": run.split, "matcher": run.matcher, "solver": run.solver,
        "queries": n, "accepted": len(ok),
        **{f"recall@{t:g},{r:g}": sum(within(q, (t, r)) for q in ok) / n for t, r in THRESHOLDS},
        "median_translation_rel": float(np.median(rel)) if n else float("nan"),
        "median_rotation_deg": float(np.median(rot)) if n else float("nan"),
        "precision": len(good) / len(ok) if ok else float("nan"),
        "wrong_accepted": len(ok) - len(good),
        "time_per_query_s": float(np.mean([q.time_s for q in run.queries])) if n else 0.0,
        "extract_per_query_s": float(np.mean([q.extract_s for q in run.queries]))
        if n and all(q.extract_s is not None for q in run.queries) else float("nan"),
        "map_mb": float(np.mean([q.map_mb for q in run.queries]))
        if n and all(q.map_mb is not None for q in run.queries) else float("nan"),
    }


def save_records(path: Path, records: Iterable[RunRecord]) -> None:
    write_text_atomic(path, json.dumps([asdict(r) for r in records], indent=1,
                                       default=json_default))


def load_records(path: Path) -> list[RunRecord]:
    try:
        data = json.loads(Path(path).read_text())
        return [RunRecord(**{**r, "queries": [QueryRecord(**q) for q in r["queries"]]})
                for r in data]
    except (OSError, ValueError, TypeError, KeyError) as err:
        raise DgclocError(f"not a benchmark records file ({err})", path) from None

