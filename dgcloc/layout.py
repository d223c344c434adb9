"""Where dgcloc puts its files and where it looks for them.

A work directory holds one run's stage files under fixed names (hloc's where hloc has one),
so each stage finds its inputs from ``--workdir`` alone. A benchmark dataset lives under a
data root in hloc's layout (``datasets/<dataset>``, or ``$DGCLOC_DATA/<dataset>``) and a run
of one of its scenes goes to ``outputs/<dataset>/<scene>``, so ``dgcloc localize --scene
chess`` needs no path at all.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import DgclocError

FEATURES = "features.h5"
MAP = "map.h5"
QUERY_PAIRS = "pairs-query.txt"
QUERIES = "queries.txt"  # written with gt_poses.txt by `dgcloc map --holdout`
GT_POSES = "gt_poses.txt"
POSES = "poses.txt"
STAGES = "stages.json"  # how pairs-query.txt was made (a text file cannot say it)
MATCHES_GLOB = "matches-*.h5"
POSES_GLOB = "poses*.txt"

# Database images retrieved per query, as in hloc's NetVLAD/DenseVLAD top-10 pair lists (the
# covisibility pairs file is named after it: pairs-db-covis10.txt).
TOPK = 10
DATA_ENV = "DGCLOC_DATA"
SHARED_ENV = "DGCLOC_SHARED"
DATA_DIR = Path("datasets")
OUTPUTS_DIR = Path("outputs")
# The DGC-GNN weights shipped inside the package (docs/model_card.md).
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "dgcgnn_dgcloc.pt"


def default_weights() -> Path:
    """The shipped weights file, refused in one line in a build that lacks it."""
    if not DEFAULT_WEIGHTS.exists():
        raise DgclocError("no default DGC-GNN weights are shipped yet; give a weights path")
    return DEFAULT_WEIGHTS


def covisibility_pairs(topk: int) -> str:
    return f"pairs-db-covis{topk}.txt"


def with_suffix(name: str, suffix: str) -> str:
    """``features.h5`` + ``-xfeat`` → ``features-xfeat.h5``: a second detector's stage file
    beside the first's."""
    stem, dot, ext = name.rpartition(".")
    return f"{stem}{suffix}{dot}{ext}"


def matches(matcher: str) -> str:
    return f"matches-{matcher}.h5"


def poses_for_matches(matches_path: Path, folder: Path) -> Path:
    """``matches-dgcgnn.h5`` → ``<folder>/poses-dgcgnn.txt``: poses named after their
    matches, so the runs of two matchers share a work directory."""
    tag = Path(matches_path).stem.removeprefix("matches-") or "matches"
    return Path(folder) / f"poses-{tag}.txt"


def log_for(poses_path: Path) -> Path:
    """``poses.txt`` → ``poses_log.json``; ``poses-dgcgnn.txt`` → ``poses-dgcgnn_log.json``."""
    poses_path = Path(poses_path)
    return poses_path.with_name(f"{poses_path.stem}_log.json")


def report_dir_for(poses_path: Path) -> Path:
    """``poses-dgcgnn.txt`` → ``report-dgcgnn/`` beside it, the report of those poses alone."""
    poses_path = Path(poses_path)
    return poses_path.parent / f"report-{poses_path.stem.removeprefix('poses-')}"


def newest(folder: Path, pattern: str) -> Path | None:
    """The most recently written file of ``folder`` matching ``pattern`` (None if none)."""
    files = [p for p in Path(folder).glob(pattern) if p.is_file()]
    return max(files, key=lambda p: (p.stat().st_mtime_ns, p.name), default=None)


def image_root_of(feature_path: Path) -> Path | None:
    """The image folder an existing features file was extracted from (None without one)."""
    from .io.features import features_provenance

    if not Path(feature_path).is_file():
        return None
    root = features_provenance(feature_path).settings.get("image_root")
    return Path(root) if isinstance(root, str) else None


def dataset_of(scene: str) -> str:
    """The benchmark dataset that has a scene of this name (case-insensitive, aliases too)."""
    from .datasets import DATASETS

    holders = []
    for name, info in DATASETS.items():
        try:
            info.scene(scene)
        except DgclocError:
            continue
        holders.append(name)
    if not holders:
        known = "; ".join(f"{name}: {', '.join(info.scenes)}" for name, info in DATASETS.items())
        raise DgclocError(f"unknown scene {scene!r}; scenes: {known}")
    if len(holders) > 1:
        raise DgclocError(f"scene {scene!r} is in several datasets ({', '.join(holders)}); "
                          "give --dataset")
    return holders[0]


def data_root(dataset: str, root: Path | None = None) -> Path:
    """``root``, else ``$DGCLOC_DATA/<dataset>``, else ``datasets/<dataset>`` (hloc's layout)."""
    if root is not None:
        return Path(root)
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV]) / dataset
    return DATA_DIR / dataset


def outputs_dir(dataset: str, scene: str) -> Path:
    """``outputs/<dataset>/<scene>``, relative to the current folder."""
    return OUTPUTS_DIR / dataset / scene


def shared_folder() -> Path:
    """``$DGCLOC_SHARED``, else the ``shared/`` folder beside a source checkout."""
    if os.environ.get(SHARED_ENV):
        return Path(os.environ[SHARED_ENV])
    return Path(__file__).resolve().parents[2] / "shared"
