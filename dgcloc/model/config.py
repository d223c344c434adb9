"""Every constant of the DGC-GNN matcher in one place (spec §6 "default inference config").

The defaults are the released model (`OTMatcherCls`, p3d_type `bvs`, shared position encoder,
att_layers [self, cross, self, cross]); the switches below turn it into the paper's ablations.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

# §2.12 classifier probability above which a candidate is a match. An inference setting, not a
# hyper-parameter: the same weights are run with other values (the README's 0.7 for Cambridge),
# so it is given to each forward, matcher and benchmark call and this is its one default.
MATCH_THRESHOLD = 0.5

GlobalEmbedding = Literal["gcn", "off", "cluster_label"]
AttLayer = Literal["self", "cross"]

_GLOBAL_EMBEDDINGS = ("gcn", "off", "cluster_label")


@dataclass(frozen=True)
class DGCGNNConfig:
    """Hyper-parameters of :class:`~dgcloc.model.DGCGNN`; frozen so a model's config cannot drift
    from the weights it was built with."""

    # §2.1 encoders: PointResNet position (2-D bearings) + colour encoders, summed.
    feature_dim: int = 128
    bearing_dim: int = 2
    color_dim: int = 3
    encoder_blocks: int = 12
    use_color: bool = True
    # §2.2 per-point L2 normalisation of the encoder output (a DGC-GNN addition, absent in GoMatch).
    normalize_local: bool = True
    l2_eps: float = 1e-12
    instance_norm_eps: float = 1e-5
    # §2.3-2.6 global graph on K coarse clusters of the bearings.
    global_embedding: GlobalEmbedding = "gcn"
    coarse_clusters: int = 10
    kmeans_iters: int = 10
    coarse_k: int = 4
    use_angular: bool = True
    angular_factor: float = 0.5
    pe_dim: int = 128
    num_heads: int = 4
    leaky_slope: float = 0.2
    knn_clamp: float = 1e-12
    # §2.8 initial self (EdgeConv, kNN in bearing space) and cross (LoFTR linear attention) layers.
    local_k: int = 10
    att_layers: tuple[AttLayer, ...] = ("self", "cross", "self", "cross")
    linear_attention_eps: float = 1e-6
    # §2.9 hierarchical cluster attention: K=4 groups, then K=2 sub-groups; groups <21 skipped.
    use_cluster_attention: bool = True
    hier_groups: tuple[int, int] = (4, 2)
    hier_min_group: int = 21
    # §2.10 optimal transport.
    sinkhorn_eps: float = 0.1
    sinkhorn_iters: int = 20
    sinkhorn_tol: float = 1e-6
    bin_cost_init: float = 1.0
    ot_cost_clamp: float = 1e-30
    # §2.11-2.12 mutual NN (union fallback when <= 4 mutual pairs) and the inlier classifier
    # (its threshold is :data:`MATCH_THRESHOLD`, given at inference).
    mutual_fallback: int = 4
    classifier_dim: int = 128
    classifier_blocks: int = 4

    def __post_init__(self) -> None:
        if self.global_embedding not in _GLOBAL_EMBEDDINGS:
            raise ValueError(f"global_embedding must be one of {_GLOBAL_EMBEDDINGS}")
        if any(layer not in ("self", "cross") for layer in self.att_layers):
            raise ValueError(f"att_layers entries must be 'self' or 'cross': {self.att_layers}")
        if self.feature_dim % self.num_heads or self.pe_dim % 2:
            raise ValueError("feature_dim must divide by num_heads and pe_dim must be even")
        if self.kmeans_iters < 1 or self.sinkhorn_iters < 1:
            raise ValueError("kmeans_iters and sinkhorn_iters must be >= 1")
        # JSON/torch round trips turn tuples into lists; normalise so equality and hashing hold.
        object.__setattr__(self, "att_layers", tuple(self.att_layers))
        object.__setattr__(self, "hier_groups", tuple(self.hier_groups))

    @property
    def global_dim(self) -> int:
        """Width of the global half of the local-stage features (0 without a global embedding)."""
        return {"gcn": self.feature_dim, "cluster_label": self.pe_dim, "off": 0}[
            self.global_embedding
        ]

    @property
    def desc_dim(self) -> int:
        """Width of the features seen by the attention layers, OT and the classifier."""
        return self.feature_dim + self.global_dim

    @classmethod
    def gomatch(cls) -> DGCGNNConfig:
        """GoMatch-like preset: bearings only, no global graph, no cluster attention,
        [self, cross, self], and no L2 normalisation of the encoder output."""
        return cls(
            use_color=False,
            normalize_local=False,
            global_embedding="off",
            use_cluster_attention=False,
            att_layers=("self", "cross", "self"),
        )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DGCGNNConfig:
        """Build from :func:`dataclasses.asdict` output; unknown keys are an error, not ignored."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown DGCGNNConfig fields: {unknown}")
        return cls(**values)
