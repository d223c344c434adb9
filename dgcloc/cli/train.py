"""``dgcloc train-data`` and ``dgcloc train``: training samples and the DGC-GNN trainer."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import check_count, console


def train_data(
    kind: Annotated[str, typer.Argument(help="sfm | rgbd | synthetic")],
    output: Annotated[Path, typer.Option(help="Sample cache (.h5) to write or extend.")],
    n: Annotated[int | None, typer.Option("-n", help="Number of samples (all when None).")] = None,
    seed: Annotated[int, typer.Option(help="Seed (same seed, same samples).")] = 0,
    images: Annotated[
        list[Path] | None, typer.Option(help="sfm: image folder (reconstructed unless --sfm).")
    ] = None,
    sfm: Annotated[list[Path] | None, typer.Option(help="sfm: COLMAP model per --images.")] = None,
    megadepth: Annotated[Path | None, typer.Option(help="sfm: MegaDepth root.")] = None,
    scene: Annotated[list[str] | None, typer.Option(help="sfm: MegaDepth scene id.")] = None,
    rgbd: Annotated[list[Path] | None, typer.Option(help="rgbd: scene folder.")] = None,
    rgbd_format: Annotated[str, typer.Option(help="rgbd: 7scenes | scannet.")] = "7scenes",
    pairs: Annotated[Path | None, typer.Option(help="rgbd: pair file (query db).")] = None,
    textures: Annotated[
        list[Path] | None, typer.Option(help="synthetic: folders of photos used as textures.")
    ] = None,
    db_per_query: Annotated[int, typer.Option(help="Database images per query.")] = 1,
    detector: Annotated[str, typer.Option(
        help="sfm: keypoints of both sides, sift | xfeat (the model is then re-triangulated "
             "on them; dgcloc\\[learned]).")] = "sift",
    overwrite: Annotated[bool, typer.Option(help="Start the cache afresh.")] = False,
    trust_pickle: Annotated[
        bool,
        typer.Option(help="sfm: allow MegaDepth's scene_info npz, which holds pickled Python "
                          "objects that can run code when loaded; only for files from a source "
                          "you trust (D2-Net's preprocessing)."),
    ] = False,
):
    """Build training samples (query keypoints vs. db 3D points with GT) into an h5 cache."""
    from ..options import NON_NEGATIVE_INT, check_number
    from ..training.cache import main as cache_main

    check_count("-n", n)
    check_number("--seed", seed, NON_NEGATIVE_INT)
    check_count("--db-per-query", db_per_query)
    path = cache_main(kind, output, n, seed, overwrite, trust_pickle=trust_pickle,
                      images=images or (), sfm=sfm or (),
                      megadepth=megadepth, scenes=scene or (), rgbd=rgbd or (),
                      rgbd_format=rgbd_format, pairs=pairs, textures=textures or (),
                      db_per_query=db_per_query, detector=detector)
    console.print(f"samples: {path}")


def train(
    config: Annotated[Path, typer.Option(help="Training config (JSON; see docs/training.md).")],
    output: Annotated[Path | None, typer.Option(help="Run folder (overrides the config).")] = None,
    resume: Annotated[Path | None, typer.Option(help="Continue from this checkpoint.")] = None,
    max_steps: Annotated[int | None, typer.Option(help="Stop after this many steps.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (overrides the config).")] = None,
):
    """Train the DGC-GNN matcher (spec §3); also under `torchrun --nproc_per_node K`."""
    from ..training.config import TrainConfig
    from ..training.trainer import main as train_main

    check_count("--max-steps", max_steps)
    cfg = TrainConfig.from_file(config, output=str(output) if output else None,
                                max_steps=max_steps, seed=seed)
    summary = train_main(cfg, resume)
    console.print_json(data=summary)


def _recipe_default(name: str) -> str:
    """The recipe's default for an option's help (dgcloc.adapt is its one home), read without
    building a config (that would import torch for --help)."""
    from dataclasses import fields

    from .. import adapt

    defaults = {f.name: f.default for f in fields(adapt.AdaptConfig)}
    value = adapt.RECIPE[name] if name in adapt.RECIPE else defaults[name]
    if name == "outlier_rate":
        return "natural" if value is None else f"{value[0]:g},{value[1]:g}"
    if name == "freeze":
        return "none" if not value else " ".join(value)
    return f"{value:g}" if isinstance(value, float) else str(value)


AdaptStart = Annotated[Path | None, typer.Option(
    help="Weights to start from (default: the shipped ones; an imported or authors' checkpoint "
         "works too).")]
AdaptHoldout = Annotated[list[str] | None, typer.Option(
    help="Images held out of the map (queries): never used. Repeatable.")]
AdaptWorkdir = Annotated[Path | None, typer.Option(
    help="Samples and checkpoints (default: <output>_adapt/).")]


def adapt(
    images: Annotated[Path, typer.Option(help="The map's image folder.")],
    sfm: Annotated[Path, typer.Option(help="The map's COLMAP model (database images).")],
    output: Annotated[Path, typer.Option(help="Adapted weights to write (.pt), for --weights; "
                                              "a .json/.md record and a .png curve beside.")],
    weights: AdaptStart = None,
    minutes: Annotated[
        float | None, typer.Option(help="Training-time budget (default: "
                                        f"{_recipe_default('minutes')}, unless --steps).")
    ] = None,
    steps: Annotated[int | None, typer.Option(help="Step budget instead of minutes.")] = None,
    holdout: AdaptHoldout = None,
    lr: Annotated[float | None, typer.Option(
        help=f"Adam learning rate (default: {_recipe_default('lr')}).")] = None,
    batch_size: Annotated[int | None, typer.Option(
        help=f"Samples per step (default: {_recipe_default('batch_size')}).")] = None,
    outlier_rate: Annotated[str | None, typer.Option(
        help="Outlier ratio range drawn per sample, low,high; 'natural': the pairs as they are "
             f"(default: {_recipe_default('outlier_rate')}).")] = None,
    loss: Annotated[str | None, typer.Option(
        help=f"OT loss: balanced | reference (default: {_recipe_default('loss')}).")] = None,
    freeze: Annotated[
        list[str] | None,
        typer.Option(help="Model module kept fixed (e.g. pos_encoder). Repeatable (default: "
                          f"{_recipe_default('freeze')})."),
    ] = None,
    pairs_per_image: Annotated[int | None, typer.Option(
        help="Covisible db images each db image is paired with (default: "
             f"{_recipe_default('pairs_per_image')}).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (same seed, same run).")] = None,
    threads: Annotated[int | None, typer.Option(help="CPU threads (1: bit-reproducible).")] = None,
    workdir: AdaptWorkdir = None,
):
    """Fine-tune DGC-GNN on the map's own database images (no query image is used);
    rerunning resumes, a larger budget continues."""
    from ..adapt import AdaptConfig
    from ..adapt import main as adapt_main
    from ..errors import DgclocError

    if minutes is not None and steps is not None:
        raise DgclocError("give --minutes or --steps, not both")
    # options not given keep the recipe's defaults
    train = {k: v for k, v in {"lr": lr, "batch_size": batch_size, "loss": loss, "seed": seed,
                               "num_threads": threads, "freeze": freeze}.items() if v is not None}
    if outlier_rate is not None:
        train["outlier_rate"] = _outlier_rate(outlier_rate)
    given = {k: v for k, v in {"weights": weights, "minutes": minutes, "steps": steps,
                               "pairs_per_image": pairs_per_image}.items() if v is not None}
    if steps is not None:
        given["minutes"] = None  # the budget is in steps
    conf = AdaptConfig(**given, train=_recipe(train))
    record = adapt_main(images, sfm, output, conf, holdout or (), workdir, console=console)
    console.print(f"adapted weights: {record.output} ({record.steps} steps, "
                  f"{record.train_minutes:.2f} min, {record.samples} samples from "
                  f"{record.images} db images); use them with --weights")


def _recipe(changes: dict):
    """The adaptation's TrainConfig with the options given; TrainConfig names its fields in
    its errors, the message names the options instead."""
    from ..adapt import recipe
    from ..errors import DgclocError

    try:
        return recipe(**changes)
    except DgclocError as err:
        field_name = str(err).split(" ", 1)[0]
        if field_name not in changes:
            raise
        option = "--threads" if field_name == "num_threads" else \
            f"--{field_name.replace('_', '-')}"
        raise DgclocError(str(err).replace(field_name, option, 1)) from None


def _outlier_rate(text: str) -> tuple[float, float] | None:
    from ..errors import DgclocError

    if text == "natural":
        return None
    try:
        low, high = (float(v) for v in text.split(","))
    except ValueError:
        raise DgclocError(f"--outlier-rate must be low,high or natural, got {text!r}") from None
    return low, high
