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

from .attention import EdgeConv, LoFTRLayer
from .classifier import MatchClassifier
from .config import DGCGNNConfig
from .encoders import PointResNet, run_together
from .gcn import CoarseGraph, SinusoidalEmbedding
from .graph import NeighbourGraph, knn_graph
from .hierarchical import HierarchicalAttention
from .kmeans import cluster_mean, kmeans
from .matching import mutual_candidates
from .segments import Segments
from .sinkhorn import augment_cost, log_sinkhorn, pairwise_l2

Output = dict[str, Any]


class _Recorder:
    """Collects per-sample intermediates under the fixture's key names (only when asked for)."""

    def __init__(self, batch: int) -> None:
        self.samples: list[dict[str, Tensor]] = [{} for _ in range(batch)]

    def sides(self, name: str, x2: Tensor, x3: Tensor, n: int, seg3: Segments) -> None:
        """Record ``name2d``/``name3d`` from a packed 2D tensor (1 or B copies) and packed 3D."""
        copies = x2.shape[0] // max(n, 1) if n else 1
        for b, part in enumerate(seg3.split(x3)):
            lo = (b if copies > 1 else 0) * n
            self.samples[b][f"{name}2d"] = x2[lo : lo + n]
            self.samples[b][f"{name}3d"] = part

    def each(self, name: str, values: Sequence[Tensor]) -> None:
        for sample, value in zip(self.samples, values, strict=True):
            sample[name] = value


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
        if cfg.global_embedding == "gcn":
            self.global_graph = CoarseGraph(cfg)
        elif cfg.global_embedding == "cluster_label":
            self.label_embedding = SinusoidalEmbedding(cfg.pe_dim)
        dim = cfg.desc_dim
        self.init_layers = nn.ModuleList(
            EdgeConv(dim, eps, cfg.leaky_slope)
            if kind == "self"
            else LoFTRLayer(dim, cfg.num_heads, cfg.linear_attention_eps)
            for kind in cfg.att_layers
        )
        if cfg.use_cluster_attention:
            self.hierarchical = HierarchicalAttention(cfg)
        self.bin_cost = nn.Parameter(torch.tensor(cfg.bin_cost_init))
        self.classifier = MatchClassifier(cfg)

    def forward(
        self,
        pts2d: Tensor,
        color2d: Tensor,
        pts3d: Tensor,
        color3d: Tensor,
        return_intermediates: bool = False,
    ) -> Output:
        """Match one 2D set against one 3D set. See :meth:`forward_batch` for the outputs."""
        return self.forward_batch(pts2d, color2d, [pts3d], [color3d], None, return_intermediates)[0]

    def forward_batch(
        self,
        pts2d: Tensor,
        color2d: Tensor,
        pts3d: Sequence[Tensor] | Tensor,
        color3d: Sequence[Tensor] | Tensor,
        mask3d: Tensor | None = None,
        return_intermediates: bool = False,
    ) -> list[Output]:
        """Match one 2D set against B 3D sets; result b equals ``forward`` on sample b.

        ``pts3d``/``color3d`` are lists of (M_b, 2)/(M_b, 3) tensors, or padded (B, M, ·) tensors
        with a (B, M) boolean ``mask3d`` of valid rows.

        Each output dict holds ``scores`` (M_b+1, N+1) transport plan, ``log_scores`` its log,
        ``candidates`` (K, 2) mutual-NN pairs (i3d, i2d) in row-major order, ``cls_logits`` and
        ``cls_probs`` (K,), ``match_probs`` (M_b+1, N+1) (−1 except at the candidates),
        ``matches`` (L, 2) candidates with probability above the threshold and their
        ``match_scores`` (L,), ``sinkhorn_iters``; plus the fixture-named intermediates when
        ``return_intermediates``.
        """
        pts3d, color3d = _as_lists(pts3d, color3d, mask3d)
        _check_inputs(pts2d, color2d, pts3d, color3d, self.cfg)
        cfg = self.cfg
        n = pts2d.shape[0]
        rec = _Recorder(len(pts3d)) if return_intermediates else None
        # Encoder layout: [2D; 3D_1; ...; 3D_B], one set per side.
        enc_segs = Segments([n, *(p.shape[0] for p in pts3d)], pts2d.device)
        seg3 = Segments(enc_segs.lengths[1:], pts2d.device)
        bearings = torch.cat([pts2d, *pts3d]).float()
        with _stage("encoders"):
            local = self._encode(bearings, torch.cat([color2d, *color3d]), enc_segs, seg3, rec)
        with _stage("global_graph"):
            x = torch.cat([local, self._global_features(bearings, local, enc_segs, rec)], dim=1)
            if rec and cfg.global_embedding != "off":
                rec.sides("concat", x[:n], x[n:], n, seg3)
        with _stage("init_layers"):
            x2, x3 = self._initial_layers(x, bearings, enc_segs, seg3, rec)
        if cfg.use_cluster_attention:
            with _stage("cluster_attention"):
                x2, x3 = self._hierarchical(x2, x3, n, seg3, rec)
            if rec:
                rec.sides("hier_desc", x2, x3, n, seg3)
        f2 = F.normalize(x2, dim=1, eps=cfg.l2_eps).view(len(pts3d), n, x2.shape[1])
        f3 = F.normalize(x3, dim=1, eps=cfg.l2_eps)
        if rec:
            rec.sides("final_desc", f2.flatten(0, 1), f3, n, seg3)
        with _stage("sinkhorn"):
            if seg3.num == 1:
                f3_pad = f3[None]
            else:
                f3_pad = f3.new_zeros(seg3.num, max(seg3.lengths), f3.shape[1])
                f3_pad[seg3.ids, seg3.local_index()] = f3
            with torch.autocast(f2.device.type, enabled=False):
                cost = pairwise_l2(f3_pad.float(), f2.float(), cfg.ot_cost_clamp)
            rows = seg3.lengths_t
            log_p, iters = log_sinkhorn(
                augment_cost(cost, rows, self.bin_cost),
                rows,
                n,
                cfg.sinkhorn_eps,
                cfg.sinkhorn_iters,
                cfg.sinkhorn_tol,
            )
        if rec:
            rec.each("ot_cost", [cost[b, :m] for b, m in enumerate(seg3.lengths)])
        with _stage("classifier"):
            return self._classify(log_p, iters, f2, f3_pad, seg3, rec)

    def _encode(
        self,
        bearings: Tensor,
        colors: Tensor,
        segs: Segments,
        seg3: Segments,
        rec: _Recorder | None,
    ) -> Tensor:
        """Position (+ colour) PointResNets, summed, then per-point L2 normalisation."""
        cfg = self.cfg
        n = segs.lengths[0]
        if cfg.use_color:
            pos, col = run_together(
                [self.pos_encoder, self.color_encoder], [bearings, colors.float()], segs
            )
            desc = pos + col
        else:
            pos = desc = self.pos_encoder(bearings, segs)
        local = F.normalize(desc, dim=1, eps=cfg.l2_eps) if cfg.normalize_local else desc
        if rec:
            rec.sides("enc_pos", pos[:n], pos[n:], n, seg3)
            if cfg.use_color:
                rec.sides("enc_col", col[:n], col[n:], n, seg3)
            rec.sides("enc_desc", desc[:n], desc[n:], n, seg3)
            rec.sides("norm_desc", local[:n], local[n:], n, seg3)
        return local

    def _initial_layers(
        self,
        x: Tensor,
        bearings: Tensor,
        segs: Segments,
        seg3: Segments,
        rec: _Recorder | None,
    ) -> tuple[Tensor, Tensor]:
        """[self, cross, ...]; the 2D rows exist once until the first cross layer needs a copy
        per sample. Returns the 2D rows (B·N, C) and the packed 3D rows."""
        cfg = self.cfg
        n, batch = segs.lengths[0], seg3.num
        graph = knn_graph(bearings, segs, cfg.local_k, cfg.knn_clamp)
        if rec:
            rec.sides("knn_idx", graph.local[:n], graph.local[n:], n, seg3)
        x2, x3 = x[:n], x[n:]
        groups2 = torch.arange(batch, device=x.device).repeat_interleave(n) if batch > 1 else None
        groups3 = seg3.ids if batch > 1 else None
        for i, (kind, layer) in enumerate(zip(cfg.att_layers, self.init_layers, strict=True)):
            if kind == "self":
                out = layer(torch.cat([x2, x3]), graph)
                x2, x3 = out[: x2.shape[0]], out[x2.shape[0] :]
            else:
                if x2.shape[0] != batch * n:
                    x2, graph = _copy_2d(x2, graph, batch, n, seg3)
                x2 = layer(x2, x3, groups2, groups3, batch)
                x3 = layer(x3, x2, groups3, groups2, batch)
            if rec:
                rec.sides(f"init{i}_{kind}_desc", x2, x3, n, seg3)
        if x2.shape[0] != batch * n:
            x2 = x2.repeat(batch, 1)
        return x2, x3

    def _global_features(
        self, bearings: Tensor, local: Tensor, segs: Segments, rec: _Recorder | None
    ) -> Tensor:
        """Per-point global half of the features: its coarse cluster's GCN output (or label)."""
        cfg = self.cfg
        if cfg.global_embedding == "off":
            return local.new_zeros(local.shape[0], 0)
        k = cfg.coarse_clusters
        labels, centres = kmeans(bearings, segs.ids, segs.num, k, cfg.kmeans_iters)
        if rec:
            _record_sets(rec, "coarse_labels", segs.split(labels))
            _record_sets(rec, "coarse_centers", list(centres))
        if cfg.global_embedding == "cluster_label":
            return self.label_embedding(labels)
        cluster = segs.ids * k + labels
        pooled = cluster_mean(local, cluster, segs.num * k).view(segs.num, k, -1)
        glob, knn = self.global_graph(pooled, centres)
        if rec:
            _record_sets(rec, "cluster_feat", list(pooled))
            _record_sets(rec, "coarse_knn_idx", list(knn))
            _record_sets(rec, "gcn", list(glob))
        return glob.reshape(segs.num * k, -1)[cluster]

    def _hierarchical(
        self, x2: Tensor, x3: Tensor, n: int, seg3: Segments, rec: _Recorder | None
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
        if rec:
            rec.each("hier_l1_labels", joint.split(out.level1_labels))
            rec.each("hier_l1_att_out", joint.split(out.level1_out))
            rec.each("hier_l2_labels", joint.split(out.level2_labels))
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
        rec: _Recorder | None,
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
            keep = p_s > cfg.match_threshold
            out: Output = {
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
            if rec:
                out.update(rec.samples[s])
            outputs.append(out)
        return outputs


def _stage(name: str) -> torch.profiler.record_function:
    """Profiler label of a pipeline stage (read by :mod:`.bench`); near-free when not profiling."""
    return torch.profiler.record_function(f"dgcgnn.{name}")


def _record_sets(rec: _Recorder, name: str, per_set: Sequence[Tensor]) -> None:
    """Record an enc-layout per-set value: set 0 is the shared 2D side, set 1+b sample b's 3D."""
    for b in range(len(rec.samples)):
        rec.samples[b][f"{name}2d"] = per_set[0]
        rec.samples[b][f"{name}3d"] = per_set[1 + b]


def _copy_2d(
    x2: Tensor, graph: NeighbourGraph, batch: int, n: int, seg3: Segments
) -> tuple[Tensor, NeighbourGraph]:
    """Give every sample its own copy of the 2D rows (and of their kNN graph)."""
    rows = torch.cat(
        [
            torch.arange(n, device=x2.device).repeat(batch),
            n + torch.arange(seg3.total, device=x2.device),
        ]
    )
    segs = Segments([n] * batch + seg3.lengths, x2.device)
    return x2.repeat(batch, 1), graph.select(rows, segs)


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
