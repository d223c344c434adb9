"""``dgcloc weights``: the authors' checkpoint and dgcloc training checkpoints as weights files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import console

app = typer.Typer(help="DGC-GNN weights: import the authors' checkpoint, export a "
                  "training checkpoint.",
                  no_args_is_help=True)


@app.command("import")
def import_(
    src: Annotated[Path, typer.Argument(help="The authors' Lightning checkpoint (best.ckpt).")],
    dst: Annotated[Path, typer.Argument(help="dgcloc weights file to write.")],
):
    """Convert an authors' checkpoint without pytorch_lightning and without running its code."""
    from ..model import import_authors_checkpoint

    cfg = import_authors_checkpoint(src, dst)
    console.print(f"weights: {dst} (att_layers {list(cfg.att_layers)}, colour {cfg.use_color})")


@app.command("export")
def export(
    src: Annotated[Path, typer.Argument(help="A dgcloc training checkpoint (RUN/last.ckpt).")],
    dst: Annotated[Path, typer.Argument(help="dgcloc weights file to write.")],
    half: Annotated[bool, typer.Option(help="Store weight matrices in float16 (as shipped).")]
    = False,
):
    """Turn a training checkpoint into a weights file for --weights."""
    from ..training.checkpoints import export_weights

    step = export_weights(src, dst, half=half)
    console.print(f"weights: {dst} (step {step})")
