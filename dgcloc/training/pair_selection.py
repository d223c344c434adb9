"""Which (query, db) pairs a training source samples, as MegaDepth's preprocessing picks them.

One rule for both pair-based sources (spec §5.1, §3.3): the SfM source applies it to the
covisibility overlap of its views, the RGB-D source to the depth overlap of its frames. Their
configs extend :class:`PairSelection`, so the pair fields are spelled once and a cache's
``describe()`` records them flat, as before this class existed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PairSelection:
    """Overlap window, partner counts and seed of the pair draw; defaults = the reference."""

    min_overlap: float = 0.35
    max_overlap: float = 1.0
    min_partners: int = 3
    max_partners: int = 10
    db_per_query: int = 1  # 1 = the reference's top-1 training pair
    max_queries: int = 500
    pair_seed: int = 0

    def select(self, overlap: np.ndarray) -> list[tuple[int, int]]:
        """(query, db) index pairs of an ``overlap[q, d]`` matrix.

        Queries in a random order, at most ``max_queries``; each needs ``min_partners`` db
        views with overlap in [min, max], keeps up to ``max_partners`` shuffled, and the first
        ``db_per_query`` of those become pairs.
        """
        rng = np.random.default_rng(self.pair_seed)
        pairs: list[tuple[int, int]] = []
        n_queries = 0
        for q in rng.permutation(len(overlap)):
            if n_queries >= self.max_queries:
                break
            ok = (overlap[q] >= self.min_overlap) & (overlap[q] <= self.max_overlap)
            ok[q] = False
            partners = np.flatnonzero(ok)
            if len(partners) < self.min_partners:
                continue
            n_queries += 1
            partners = rng.permutation(partners)[: self.max_partners]
            pairs.extend((int(q), int(d)) for d in partners[: self.db_per_query])
        return pairs
