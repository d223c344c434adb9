"""Stage 3 — which database images each query is matched against.

Two sources, as in hloc: covisibility in the map (database–database pairs, e.g. for
training or triangulation) and, for queries without a given pair file, a weight-free
global retrieval: **VLAD on RootSIFT** (Jégou et al. 2010; DenseVLAD of the 7Scenes
pair files is its densely sampled variant). The vocabulary is a seeded k-means on the
database descriptors, so nothing learned is downloaded and results are reproducible.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import track
from scipy.cluster.vq import kmeans2

from .errors import DgclocError
from .io.features import read_features_many
from .io.text import write_pairs
from .options import COUNT, check_number
from .scene_map import SceneMap


@dataclass(frozen=True)
class RetrievalConfig:
    num_words: int = 64
    kmeans_iterations: int = 20
    max_training_descriptors: int = 100_000
    seed: int = 0


def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """Hellinger-normalised SIFT (Arandjelović & Zisserman 2012)."""
    d = np.abs(np.asarray(descriptors, dtype=np.float32))
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """Intra-normalised, power-normalised, L2-normalised VLAD vector."""
    k, dim = vocabulary.shape
    if len(descriptors) == 0:
        return np.zeros(k * dim, np.float32)
    d2 = (
        (descriptors**2).sum(1, keepdims=True)
        - 2 * descriptors @ vocabulary.T
        + (vocabulary**2).sum(1)[None]
    )
    words = d2.argmin(1)
    residuals = descriptors - vocabulary[words]
    v = np.zeros((k, dim), np.float64)
    np.add.at(v, words, residuals)
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = v.ravel()
    return (v / max(np.linalg.norm(v), 1e-12)).astype(np.float32)


def _descriptors(feature_path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    feats = read_features_many(feature_path, names, with_descriptors=True)
    out = {}
    for name, f in feats.items():
        if f.descriptors is None:
            raise DgclocError(
                f"image {name!r} has no descriptors; retrieval needs them "
                "(extract without --no-descriptors, or give --pairs)",
                feature_path,
            )
        out[name] = rootsift(f.descriptors)
    return out


def retrieval_pairs(
    feature_path: Path,
    query_names: Sequence[str],
    db_names: Sequence[str],
    topk: int,
    conf: RetrievalConfig = RetrievalConfig(),
    progress: bool = False,
) -> dict[str, list[str]]:
    """Top-k database images per query by VLAD cosine similarity (self-pairs excluded)."""
    check_number("--topk", topk, COUNT)
    if not db_names:
        raise DgclocError("retrieval needs at least one database image")
    db_desc = _descriptors(feature_path, db_names)
    q_desc = _descriptors(feature_path, query_names)
    rng = np.random.default_rng(conf.seed)
    train = np.concatenate(list(db_desc.values()))
    if len(train) > conf.max_training_descriptors:
        train = train[rng.choice(len(train), conf.max_training_descriptors, replace=False)]
    num_words = min(conf.num_words, len(train))
    vocabulary, _ = kmeans2(
        train.astype(np.float64), num_words, iter=conf.kmeans_iterations, minit="++", seed=rng
    )
    db_vlad = np.stack([vlad(db_desc[n], vocabulary) for n in track(
        db_names, description="retrieval: db images", disable=not progress)])
    pairs = {}
    for q in track(query_names, description="retrieval: queries", disable=not progress):
        sim = db_vlad @ vlad(q_desc[q], vocabulary)
        sim[[i for i, n in enumerate(db_names) if n == q]] = -np.inf
        order = np.argsort(-sim, kind="stable")[: min(topk, len(db_names))]
        pairs[q] = [db_names[i] for i in order if np.isfinite(sim[i])]
    return pairs


def covisibility_pairs(scene_map: SceneMap, topk: int) -> dict[str, list[str]]:
    """For each database image, the ``topk`` images sharing most 3D points (at least one)."""
    check_number("--topk", topk, COUNT)
    covis = scene_map.covisibility()
    pairs = {}
    for i, name in enumerate(scene_map.image_names):
        order = np.argsort(-covis[i], kind="stable")[:topk]
        pairs[name] = [scene_map.image_names[j] for j in order if covis[i, j] > 0]
    return pairs


def restrict_to_map(
    retrieval: Mapping[str, Sequence[str]], scene_map: SceneMap
) -> dict[str, list[str]]:
    """Keep only database images of the map (a pair file may list images the map lacks)."""
    known = set(scene_map.image_names)
    return {q: [d for d in dbs if d in known] for q, dbs in retrieval.items()}


def main(pairs_path: Path, retrieval: Mapping[str, Sequence[str]]) -> Path:
    write_pairs(pairs_path, retrieval)
    return pairs_path
