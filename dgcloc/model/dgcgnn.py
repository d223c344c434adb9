"""The DGC-GNN matcher (spec §2.0 data-flow table, reference `OTMatcherCls`).

One forward matches one query's 2D side against one or several database 3D sets. Point sets are
packed back to back (:mod:`.segments`); the 2D side goes through the encoders, the coarse graph
and the first "self" layer once, and is copied per sample at the first "cross" layer, after which
it depends on the 3D side it is matched against.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .classifier import MatchClassifier
from .coarse_graph import CoarseGraph, SinusoidalEmbedding
from .config import MATCH_THRESHOLD, DGCGNNConfig
from .encoders import EncoderSum, L2Normalize, PointResNet, run_together
from .hierarchical import HierarchicalAttention
from .initial_layers import InitialLayers
from .kmeans import KMeans, cluster_mean
from .matching import mutual_candidates
from .segments import Segments
from .sinkhorn import TransportCost, augment_cost, log_sinkhorn

Output = dict[str, Any]


class DGCGNN(nn.Module):
    """DGC-GNN: descriptor-free 2D-3D matching from bearing vectors and colours.

    ``model(pts2d, color2d, pts3d, color3d)`` takes unbatched float tensors (N, 2), (N, 3),
    (M, 2), (M, 3): bearings (x/z, y/z), colours in [-1, 1]. :meth:`forward_batch` matches one
    2D side against several 3D sets at once.
    """

    def __init__(self, cfg: DGCGNNConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or DGCGNNConfig()
        self.cfg = cfg
        eps = cfg.instance_norm_eps
        self.pos_encoder = PointResNet(cfg.bearing_dim, cfg.feature_dim, cfg.encoder_blocks, eps)
        if cfg.use_color:
            self.color_encoder = PointResNet(
                cfg.color_dim, cfg.feature_dim, cfg.encoder_blocks, eps
            )
        self.encoder_sum = EncoderSum()
        self.local_norm = L2Normalize(cfg.l2_eps) if cfg.normalize_local else nn.Identity()
        if cfg.global_embedding != "off":
            self.coarse_kmeans = KMeans(cfg.coarse_clusters, cfg.kmeans_iters)
        if cfg.global_embedding == "gcn":
            self.global_graph = CoarseGraph(cfg)
        elif cfg.global_embedding == "cluster_label":
            self.label_embedding = SinusoidalEmbedding(cfg.pe_dim)
        self.init_layers = InitialLayers(cfg)
        if cfg.use_cluster_attention:
            self.hierarchical = HierarchicalAttention(cfg)
        self.transport_cost = TransportCost(cfg.ot_cost_clamp)
        self.bin_cost = nn.Parameter(torch.tensor(cfg.bin_cost_init))
        self.classifier = MatchClassifier(cfg)

    def forward(
        self,
        pts2d: Tensor,
        color2d: Tensor,
        pts3d: Tensor,
        color3d: Tensor,
        match_threshold: float = MATCH_THRESHOLD,
    ) -> Output:
        """Match one 2D set against one 3D set. See :meth:`forward_batch` for the outputs."""
        return self.forward_batch(pts2d, color2d, [pts3d], [color3d], None, match_threshold)[0]

    def forward_batch(
        self,
        pts2d: Tensor,
        color2d: Tensor,
        pts3d: Sequence[Tensor] | Tensor,
        color3d: Sequence[Tensor] | Tensor,
        mask3d: Tensor | None = None,
        match_threshold: float = MATCH_THRESHOLD,
    ) -> list[Output]:
        """Match one 2D set against B 3D sets; result b equals ``forward`` on sample b.

        ``pts3d``/``color3d`` are lists of (M_b, 2)/(M_b, 3) tensors, or padded (B, M, ·) tensors
        with a (B, M) boolean ``mask3d`` of valid rows.

        Each output dict holds ``scores`` (M_b+1, N+1) transport plan, ``log_scores`` its log,
        ``candidates`` (K, 2) mutual-NN pairs (i3d, i2d) in row-major order, ``cls_logits`` and
        ``cls_probs`` (K,), ``match_probs`` (M_b+1, N+1) (−1 except at the candidates),
        ``matches`` (L, 2) candidates with probability above ``match_threshold`` and their
        ``match_scores`` (L,), ``sinkhorn_iters``. Intermediates are not returned: forward hooks
        on the stage modules see them (:func:`~dgcloc.model.intermediates.record_intermediates`).
        """
        pts3d, color3d = _as_lists(pts3d, color3d, mask3d)
        _check_inputs(pts2d, color2d, pts3d, color3d, self.cfg)
        cfg = self.cfg
        n = pts2d.shape[0]
        # Encoder layout: [2D; 3D_1; ...; 3D_B], one set per side.
        enc_segs = Segments([n, *(p.shape[0] for p in pts3d)], pts2d.device)
        seg3 = Segments(enc_segs.lengths[1:], pts2d.device)
        bearings = torch.cat([pts2d, *pts3d]).float()
        with _stage("encoders"):
            local = self._encode(bearings, torch.cat([color2d, *color3d]), enc_segs)
        with _stage("global_graph"):
            x = torch.cat([local, self._global_features(bearings, local, enc_segs)], dim=1)
        with _stage("init_layers"):
            x2, x3 = self.init_layers(x, bearings, enc_segs, seg3)
        if cfg.use_cluster_attention:
            with _stage("cluster_attention"):
                x2, x3 = self._hierarchical(x2, x3, n, seg3)
        f2 = F.normalize(x2, dim=1, eps=cfg.l2_eps).view(len(pts3d), n, x2.shape[1])
        f3 = F.normalize(x3, dim=1, eps=cfg.l2_eps)
        with _stage("sinkhorn"):
            if seg3.num == 1:
                f3_pad = f3[None]
            else:
                f3_pad = f3.new_zeros(seg3.num, max(seg3.lengths), f3.shape[1])
                f3_pad[seg3.ids, seg3.local_index()] = f3
            cost = self.transport_cost(f3_pad, f2)
            rows = seg3.lengths_t
            log_p, iters = log_sinkhorn(
                augment_cost(cost, rows, self.bin_cost),
                rows,
                n,
                cfg.sinkhorn_eps,
                cfg.sinkhorn_iters,
                cfg.sinkhorn_tol,
            )
        with _stage("classifier"):
            return self._classify(log_p, iters, f2, f3_pad, seg3, match_threshold)

    def _encode(self, bearings: Tensor, colors: Tensor, segs: Segments) -> Tensor:
        """Position (+ colour) PointResNets, summed, then per-point L2 normalisation."""
        if self.cfg.use_color:
            encodings = run_together(
                [self.pos_encoder, self.color_encoder], [bearings, colors.float()], segs
            )
        else:
            encodings = [self.pos_encoder(bearings, segs)]
        return self.local_norm(self.encoder_sum(*encodings))

    def _global_features(self, bearings: Tensor, local: Tensor, segs: Segments) -> Tensor:
        """Per-point global half of the features: its coarse cluster's GCN output (or label)."""
        cfg = self.cfg
        if cfg.global_embedding == "off":
            return local.new_zeros(local.shape[0], 0)
        k = cfg.coarse_clusters
        labels, centres = self.coarse_kmeans(bearings, segs.ids, segs.num)
        if cfg.global_embedding == "cluster_label":
            return self.label_embedding(labels)
        cluster = segs.ids * k + labels
        pooled = cluster_mean(local, cluster, segs.num * k).view(segs.num, k, -1)
        glob, _ = self.global_graph(pooled, centres)
        return glob.reshape(segs.num * k, -1)[cluster]

    def _hierarchical(
        self, x2: Tensor, x3: Tensor, n: int, seg3: Segments
    ) -> tuple[Tensor, Tensor]:
        """Run cluster attention on each sample's joint [2D; 3D] rows, then unpack the sides."""
        batch = seg3.num
        joint = Segments([n + m for m in seg3.lengths], x2.device)
        local = joint.local_index()
        ids = joint.ids
        is2d = local < n
        m_off = seg3.starts_t[ids] + (local - n)
        source = torch.where(is2d, ids * n + local, batch * n + m_off)
        out = self.hierarchical(torch.cat([x2, x3])[source], joint)
        unpacked = torch.empty_like(out.features)
        unpacked[source] = out.features
        return unpacked[: batch * n], unpacked[batch * n :]

    def _classify(
        self,
        log_p: Tensor,
        iters: Tensor,
        f2: Tensor,
        f3_pad: Tensor,
        seg3: Segments,
        match_threshold: float,
    ) -> list[Output]:
        """Mutual NN on the plans, the classifier on all candidates at once, per-sample outputs."""
        cfg = self.cfg
        batch, n, _ = f2.shape
        scores = log_p.exp()
        cand = mutual_candidates(scores.detach(), seg3.lengths_t, n, cfg.mutual_fallback)
        b, i3, i2 = cand.unbind(1)
        counts = torch.bincount(b, minlength=batch).tolist()
        pairs = torch.cat([f2[b, i2], f3_pad[b, i3]], dim=1)
        logits = self.classifier(pairs, Segments(counts, f2.device))
        probs = torch.sigmoid(logits)
        outputs: list[Output] = []
        per_sample = zip(
            cand[:, 1:].split(counts), logits.split(counts), probs.split(counts), strict=True
        )
        for s, (c_s, l_s, p_s) in enumerate(per_sample):
            m = seg3.lengths[s]
            match_probs = torch.full((m + 1, n + 1), -1.0, device=f2.device, dtype=p_s.dtype)
            match_probs[c_s[:, 0], c_s[:, 1]] = p_s.detach()
            keep = p_s > match_threshold
            outputs.append(
                {
                    "scores": scores[s, : m + 1],
                    "log_scores": log_p[s, : m + 1],
                    "candidates": c_s,
                    "cls_logits": l_s,
                    "cls_probs": p_s,
                    "match_probs": match_probs,
                    "matches": c_s[keep],
                    "match_scores": p_s[keep],
                    "sinkhorn_iters": int(iters[s]),
                }
            )
        return outputs


def _stage(name: str) -> torch.profiler.record_function:
    """Profiler label of a pipeline stage (read by :mod:`dgcloc.performance.bench`); near-free
    when not profiling."""
    return torch.profiler.record_function(f"dgcgnn.{name}")


def _as_lists(
    pts3d: Sequence[Tensor] | Tensor, color3d: Sequence[Tensor] | Tensor, mask3d: Tensor | None
) -> tuple[list[Tensor], list[Tensor]]:
    if isinstance(pts3d, Tensor):
        if pts3d.dim() != 3:
            raise ValueError("batched pts3d must be (B, M, 2) (or pass a list of (M_b, 2))")
        if mask3d is None:
            return list(pts3d), list(color3d)
        return [p[k] for p, k in zip(pts3d, mask3d, strict=True)], [
            c[k] for c, k in zip(color3d, mask3d, strict=True)
        ]
    if mask3d is not None:
        raise ValueError("mask3d is only meaningful for padded (B, M, ·) tensors")
    return list(pts3d), list(color3d)


def _check_inputs(
    pts2d: Tensor,
    color2d: Tensor,
    pts3d: list[Tensor],
    color3d: list[Tensor],
    cfg: DGCGNNConfig,
) -> None:
    if not pts3d or len(pts3d) != len(color3d):
        raise ValueError("need at least one 3D set, with as many colour arrays as point arrays")
    sides = [("2D", pts2d, color2d)] + [
        (f"3D[{b}]", p, c) for b, (p, c) in enumerate(zip(pts3d, color3d, strict=True))
    ]
    for name, pts, col in sides:
        if pts.dim() != 2 or pts.shape[1] != cfg.bearing_dim:
            raise ValueError(
                f"{name} bearings must be (n, {cfg.bearing_dim}), got {tuple(pts.shape)}"
            )
        if col.shape != (pts.shape[0], cfg.color_dim):
            raise ValueError(f"{name} colours must be ({pts.shape[0]}, {cfg.color_dim})")
