"""``dgcloc demo``: the whole pipeline on the bundled photos (and a shared capture)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .. import layout
from .common import Weights, Workdir, check_count, console


def demo(
    workdir: Workdir = Path("outputs/demo"),
    matcher: Annotated[
        list[str] | None,
        typer.Option(help="Matchers to compare (default: sift-nn and, with shipped weights, "
                          "dgcgnn)."),
    ] = None,
    topk: Annotated[int, typer.Option(help="Database images per query.")] = layout.TOPK,
    weights: Weights = None,
    shared: Annotated[
        Path | None,
        typer.Option(help="The shared data folder, for case 2 (default: $DGCLOC_SHARED, else "
                          "../shared beside the checkout; skipped when absent)."),
    ] = None,
):
    """Run everything on two real cases and report: the bundled Sacré-Cœur photos
    (leave-one-out, the hard case) and, with the shared data, a capture where DGC-GNN
    localizes."""
    from .. import demo as demo_module

    check_count("--topk", topk)
    if weights is not None and not weights.is_file():  # said now, not after case 1
        from ..errors import DgclocError

        raise DgclocError("weights not found", weights)
    options = {"dgcgnn": {"weights": weights}} if weights is not None else None
    if weights is not None and not matcher:
        matcher = ["sift-nn", "dgcgnn"]
    demo_module.main(workdir, matcher, topk, console=console, matcher_options=options,
                     shared=shared or layout.shared_folder())
