"""Stage 3 — pairs: which database images each query is matched against.

Three sources, as in hloc: a given pair file (a benchmark's retrieval), covisibility in the
map (database–database pairs, e.g. for training or triangulation) and, for queries without a
given pair file, a weight-free global retrieval: **VLAD on RootSIFT** (Jégou et al. 2010;
DenseVLAD of the 7Scenes pair files is its densely sampled variant). The vocabulary is a
seeded k-means on the database descriptors, so nothing learned is downloaded and results
are reproducible.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import track
from scipy.cluster.vq import kmeans2

from .errors import DgclocError
from .io.atomic import check_output
from .io.features import features_provenance, read_features_many
from .io.text import write_pairs
from .layout import TOPK
from .options import COUNT, check_number
from .scene_map import SceneMap, load_inputs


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
    """RootSIFT of SIFT descriptors; learned ones (XFeat's, already unit) as they are."""
    from .features import detector_of

    normalise = rootsift if detector_of(features_provenance(feature_path).settings) == "sift" \
        else (lambda d: np.asarray(d, np.float32))
    feats = read_features_many(feature_path, names, with_descriptors=True)
    out = {}
    for name, f in feats.items():
        if f.descriptors is None:
            raise DgclocError(
                f"image {name!r} has no descriptors; retrieval needs them "
                "(extract without --no-descriptors, or give --pairs)",
                feature_path,
            )
        out[name] = normalise(f.descriptors)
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
    covis = scene_map.covisibility()  # sparse: only pairs sharing a point are stored
    pairs = {}
    for i, name in enumerate(scene_map.image_names):
        lo, hi = covis.indptr[i], covis.indptr[i + 1]
        partners, shared = covis.indices[lo:hi], covis.data[lo:hi]
        order = np.lexsort((partners, -shared))[:topk]  # most shared first, ties by index
        pairs[name] = [scene_map.image_names[j] for j in partners[order]]
    return pairs


def for_queries(given: Mapping[str, Sequence[str]], queries: Iterable[str],
                source: Path | None = None) -> dict[str, list[str]]:
    """A given pair file's lists of ``queries`` (its other lines are not this run's); a query
    it does not list is an error naming the file (``source``)."""
    lists = {}
    for q in queries:
        if q not in given:
            raise DgclocError(f"no pairs for query {q!r}", source)
        lists[q] = list(given[q])
    return lists


def main(
    output: Path,
    map_path: Path | SceneMap,
    feature_path: Path | None = None,
    queries: Sequence[str] | None = None,
    topk: int = TOPK,
    given: Mapping[str, Sequence[str]] | None = None,
    progress: bool = False,
) -> dict[str, list[str]]:
    """Write the pairs that the match stage reads, and return them.

    With ``given`` (a pair file's lists, e.g. a benchmark's) its lists of ``queries``; else,
    with ``queries``, the ``topk`` db images VLAD retrieval finds for each (``feature_path``
    holds both sides' descriptors, and the map must have been made from it); else, for the
    db images themselves, their ``topk`` most covisible images in the map.
    """
    check_output(output, [feature_path, None if isinstance(map_path, SceneMap) else map_path])
    if given is not None:
        pairs = for_queries(given, queries) if queries is not None else {
            q: list(dbs) for q, dbs in given.items()}
    elif queries is not None:
        if feature_path is None:
            raise DgclocError("retrieval needs the features file (--features)")
        _, scene_map = load_inputs(feature_path, map_path)
        pairs = retrieval_pairs(feature_path, list(queries), scene_map.image_names, topk,
                                progress=progress)
    else:
        scene_map = map_path if isinstance(map_path, SceneMap) else SceneMap.load(map_path)
        pairs = covisibility_pairs(scene_map, topk)
    write_pairs(output, pairs)
    return pairs
