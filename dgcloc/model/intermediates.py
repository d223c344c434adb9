"""The reference's recorded intermediates (fixture README §4), captured with forward hooks.

The forward pass records nothing. :func:`record_intermediates` hooks the stage modules for one
forward and names what they see with the fixture's keys, e.g. ``enc_pos2d`` (position encoder,
2D rows), ``init1_cross_desc3d`` (3D rows after initial layer 1), ``hier_l1_labels`` (joint
[2D; 3D] rows), ``ot_cost``. It matches one 2D set against one 3D set, the fixtures' layout, in
which every packed tensor is simply [2D rows; 3D rows].
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from torch import Tensor, nn

from .config import MATCH_THRESHOLD
from .dgcgnn import DGCGNN
from .hierarchical import HierarchicalOutput

Hook = Callable[[nn.Module, tuple[Any, ...], Any], None]


def record_intermediates(
    model: DGCGNN,
    pts2d: Tensor,
    color2d: Tensor,
    pts3d: Tensor,
    color3d: Tensor,
    match_threshold: float = MATCH_THRESHOLD,
) -> dict[str, Any]:
    """``model(pts2d, color2d, pts3d, color3d)``'s outputs plus its intermediates.

    Stages that a config switches off report nothing (e.g. no ``coarse_labels*`` without a
    global embedding).
    """
    n = pts2d.shape[0]
    found: dict[str, Any] = {}

    def sides(name: str, packed: Tensor) -> None:
        found[f"{name}2d"], found[f"{name}3d"] = packed[:n], packed[n:]

    def per_set(name: str, stacked: Tensor) -> None:
        found[f"{name}2d"], found[f"{name}3d"] = stacked[0], stacked[1]

    def encoders(_: nn.Module, encodings: tuple[Tensor, ...], desc: Tensor) -> None:
        for name, encoding in zip(("enc_pos", "enc_col"), encodings, strict=False):
            sides(name, encoding)
        sides("enc_desc", desc)

    def coarse_kmeans(_: nn.Module, args: tuple, out: tuple[Tensor, Tensor]) -> None:
        sides("coarse_labels", out[0])
        per_set("coarse_centers", out[1])

    def global_graph(_: nn.Module, args: tuple, out: tuple[Tensor, Tensor]) -> None:
        per_set("cluster_feat", args[0])
        per_set("gcn", out[0])
        per_set("coarse_knn_idx", out[1])

    def hierarchical(_: nn.Module, args: tuple, out: HierarchicalOutput) -> None:
        found["hier_l1_labels"] = out.level1_labels
        found["hier_l1_att_out"] = out.level1_out
        found["hier_l2_labels"] = out.level2_labels
        sides("hier_desc", out.features)

    def transport_cost(_: nn.Module, args: tuple[Tensor, Tensor], cost: Tensor) -> None:
        found["final_desc2d"], found["final_desc3d"] = args[1][0], args[0][0]
        found["ot_cost"] = cost[0]

    hooks: list[tuple[nn.Module, Hook]] = [
        (model.encoder_sum, encoders),
        (model.local_norm, lambda _, args, out: sides("norm_desc", out)),
        (model.init_layers, lambda _, args, out: sides("concat", args[0])),
        (model.transport_cost, transport_cost),
        *_initial_layer_hooks(model, sides, found),
    ]
    optional = {
        "coarse_kmeans": coarse_kmeans,
        "global_graph": global_graph,
        "hierarchical": hierarchical,
    }
    hooks += [(getattr(model, k), hook) for k, hook in optional.items() if hasattr(model, k)]
    with _hooked(hooks):
        out = model(pts2d, color2d, pts3d, color3d, match_threshold)
    return {**out, **found}


def _initial_layer_hooks(
    model: DGCGNN, sides: Callable[[str, Tensor], None], found: dict[str, Any]
) -> list[tuple[nn.Module, Hook]]:
    """A "self" layer sees [2D; 3D] at once, with the kNN graph; a "cross" layer runs twice,
    first updating the 2D rows, then the 3D rows."""
    hooks: list[tuple[nn.Module, Hook]] = []
    for i, (kind, layer) in enumerate(zip(model.cfg.att_layers, model.init_layers, strict=True)):
        name = f"init{i}_{kind}_desc"
        if kind == "self":

            def edge_conv(_: nn.Module, args: tuple, out: Tensor, name: str = name) -> None:
                sides(name, out)
                sides("knn_idx", args[1].local)  # one graph, shared by all "self" layers

            hooks.append((layer, edge_conv))
        else:

            def cross(_: nn.Module, args: tuple, out: Tensor, name: str = name) -> None:
                side = "3d" if f"{name}2d" in found else "2d"  # the 2D update runs first
                found[name + side] = out

            hooks.append((layer, cross))
    return hooks


@contextmanager
def _hooked(hooks: list[tuple[nn.Module, Hook]]) -> Iterator[None]:
    handles = [module.register_forward_hook(hook) for module, hook in hooks]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()
