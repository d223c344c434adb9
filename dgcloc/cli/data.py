"""``dgcloc data``: what a benchmark dataset download holds, and a 7Scenes SfM model for users
without Sattler's (``datasets.check.explain_missing_data`` shows the same check when a
benchmark run, ``dgcloc localize --scene``, finds its data incomplete)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from .. import layout
from ..errors import DgclocError
from .common import console

app = typer.Typer(
    help="Benchmark datasets: check what is present; build a missing 7Scenes SfM model.",
    no_args_is_help=True,
)

Root = Annotated[
    Path | None,
    typer.Option(help="Dataset root (default: $DGCLOC_DATA/<dataset>, else datasets/<dataset>)."),
]


@app.command("check")
def check(
    dataset: Annotated[str, typer.Option(help="7scenes | cambridge")],
    root: Root = None,
    scene: Annotated[list[str] | None, typer.Option(help="Only these scenes. Repeatable.")] = None,
    route: Annotated[str, typer.Option(help="Route whose required files must be there.")] = "sfm",
):
    """List, per scene, the required files that are present or missing, and their sources."""
    from ..datasets import DATASETS
    from ..datasets.check import check_dataset, format_check, missing

    if dataset in DATASETS and route not in DATASETS[dataset].routes:
        raise DgclocError(f"{dataset} has no {route!r} route; routes: "
                          f"{', '.join(DATASETS[dataset].routes)}")
    root = layout.data_root(dataset, root)
    statuses = check_dataset(dataset, root, scene)
    console.print(format_check(statuses), highlight=False, markup=False, soft_wrap=True)
    absent = missing(statuses, route)
    if absent:
        Console(stderr=True).print(
            f"error: {len(absent)} file(s) needed by the {route} route are missing under {root}",
            highlight=False, markup=False)
        raise typer.Exit(1)


@app.command("triangulate")
def triangulate(
    scene: Annotated[str, typer.Option(help="7Scenes scene (e.g. stairs).")],
    root: Annotated[
        Path | None,
        typer.Option(help="7Scenes root, holding <scene>/seq-XX (default: "
                          "$DGCLOC_DATA/7scenes, else datasets/7scenes)."),
    ] = None,
    dataset: Annotated[str, typer.Option(help="Only 7scenes.")] = "7scenes",
    output: Annotated[
        Path | None,
        typer.Option(help="Model folder (default: <root>/7scenes_sfm_triangulated/<scene>/"
                          "triangulated, where the SfM route looks)."),
    ] = None,
):
    """Triangulate a 7Scenes SfM model from the dataset's poses, in Sattler's layout.

    For users without Sattler's 7scenes_sfm_triangulated download; the model is marked as
    dgcloc's (its numbers are not comparable to hloc's published ones).
    """
    from ..datasets import sevenscenes

    if dataset != "7scenes":
        raise DgclocError(f"data triangulate supports 7scenes only, not {dataset!r} "
                          "(Cambridge ships its models)")
    console.print(f"triangulating {scene} (COLMAP SIFT, fixed poses)")
    out = sevenscenes.triangulate_scene(layout.data_root(dataset, root), scene, output,
                                        progress=True)
    console.print((out / sevenscenes.TRIANGULATED_NOTE).read_text().strip(), highlight=False)
    console.print(f"model → {out}")
