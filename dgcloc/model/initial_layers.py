"""The initialisation stage of the local features (spec §2.8): by default [self, cross, self,
cross] on the 2D rows and the packed 3D rows of every sample.

"self" is an EdgeConv on the kNN graph of each side in its own bearing space; "cross" is one
LoFTR layer applied in both directions, first 2D ← L(2D, 3D), then 3D ← L(3D, new 2D). The 2D
rows exist once until the first cross layer needs a copy per sample.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import DGCGNNConfig
from .edgeconv import EdgeConv
from .graph import NeighbourGraph, knn_graph
from .linear_attention import LoFTRLayer
from .segments import Segments


class InitialLayers(nn.ModuleList):
    """The layer list of ``cfg.att_layers``, each layer shared by the 2D and 3D sides.

    A :class:`~torch.nn.ModuleList` with a forward, so its weights keep the names
    ``init_layers.<i>.*`` of the authors' layer list.
    """

    def __init__(self, cfg: DGCGNNConfig) -> None:
        dim = cfg.desc_dim
        super().__init__(
            EdgeConv(dim, cfg.instance_norm_eps, cfg.leaky_slope)
            if kind == "self"
            else LoFTRLayer(dim, cfg.num_heads, cfg.linear_attention_eps)
            for kind in cfg.att_layers
        )
        self.kinds = cfg.att_layers
        self.local_k = cfg.local_k
        self.knn_clamp = cfg.knn_clamp

    def forward(
        self, x: Tensor, bearings: Tensor, segs: Segments, seg3: Segments
    ) -> tuple[Tensor, Tensor]:
        """x packed as ``segs`` = [2D; 3D_1; ...; 3D_B], bearings likewise. Returns the 2D rows
        (B·N, C), one copy per sample, and the packed 3D rows."""
        n, batch = segs.lengths[0], seg3.num
        graph = knn_graph(bearings, segs, self.local_k, self.knn_clamp)
        x2, x3 = x[:n], x[n:]
        groups2 = torch.arange(batch, device=x.device).repeat_interleave(n) if batch > 1 else None
        groups3 = seg3.ids if batch > 1 else None
        for kind, layer in zip(self.kinds, self, strict=True):
            if kind == "self":
                out = layer(torch.cat([x2, x3]), graph)
                x2, x3 = out[: x2.shape[0]], out[x2.shape[0] :]
            else:
                if x2.shape[0] != batch * n:
                    x2, graph = _copy_2d(x2, graph, batch, n, seg3)
                x2 = layer(x2, x3, groups2, groups3, batch)
                x3 = layer(x3, x2, groups3, groups2, batch)
        if x2.shape[0] != batch * n:
            x2 = x2.repeat(batch, 1)
        return x2, x3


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
