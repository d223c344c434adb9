"""The benchmarks: ``evaluate-matching`` (2D-3D matching), ``bench`` (DGC-GNN speed) and
``benchmark localization`` (held-out photos of real captures)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .. import layout
from ..errors import DgclocError
from ..model.config import MATCH_THRESHOLD
from . import common
from .common import Bf16, MatchThreshold, Weights, check_count, console

app = typer.Typer(help="Benchmarks on real captures.", no_args_is_help=True)


def evaluate_matching(
    samples: Annotated[list[Path], typer.Option(help="Sample cache(s) from `dgcloc train-data`.")],
    output: Annotated[Path, typer.Option(help="Folder for matching.json/.md (+ sweep plot).")],
    weights: Annotated[
        list[Path] | None, typer.Option(help="DGC-GNN weights to evaluate. Repeatable.")
    ] = None,
    untrained: Annotated[bool, typer.Option(help="Add the untrained model (seed 0).")] = False,
    oracle: Annotated[bool, typer.Option(help="Add the Oracle (ground-truth matches).")] = True,
    sweep: Annotated[bool, typer.Option(help="Outlier-sensitivity sweep (ratios 1 … 0).")] = False,
    topk: Annotated[
        int,
        typer.Option("--k", help="db images per query: 1 = every sample alone; k > 1 merges a "
                                 "query's first k samples after matching (needs a cache built "
                                 "with --db-per-query k)."),
    ] = 1,
    bf16: Bf16 = False,
    match_threshold: MatchThreshold = MATCH_THRESHOLD,
):
    """The 2D-3D matching benchmark: reprojection AUC@1/5/10 px, precision, pose quantiles."""
    import torch

    from .. import evaluate_matching as em
    from ..model import DGCGNN, load_matcher
    from ..training.cache_format import read_samples

    check_count("--k", topk)
    data = [s for path in samples for s in read_samples(path)]
    fns: dict[str, em.MatchFn] = {}
    if oracle:
        fns["Oracle"] = em.oracle
    for w in weights or []:
        fns[f"DGC-GNN ({w.stem})"] = em.dgcgnn(load_matcher(w), bf16, match_threshold)
    if untrained:
        torch.manual_seed(0)
        fns["DGC-GNN (untrained)"] = em.dgcgnn(DGCGNN().eval(), bf16, match_threshold)
    if not fns:
        raise DgclocError("nothing to evaluate: give --weights, --untrained or --oracle")
    if not data:
        raise DgclocError("the sample caches hold no samples", samples[0])
    groups = em.query_groups([s.name for s in data], topk)
    if topk > 1 and max(len(g) for g in groups) < 2:
        raise DgclocError(f"--k {topk}: every query has a single db image in these caches "
                          "(build them with `dgcloc train-data --db-per-query K`)")
    results = [em.evaluate(name, data, fn, groups=groups) for name, fn in fns.items()]
    sweep_results = em.outlier_sweep(data, fns, groups=groups) if sweep else None
    em.write_results(output, results, sweep_results)
    console.print(em.markdown_table(results), highlight=False, markup=False)
    console.print(f"results: {output / 'matching.md'}")


def bench(
    output: Annotated[Path | None, typer.Option(help="Write the results as JSON.")] = None,
    sizes: Annotated[list[int] | None, typer.Option(help="N = M sizes. Repeatable.")] = None,
    runs: Annotated[int, typer.Option(help="Timed runs per setting (median).")] = 20,
    threads: Annotated[int, typer.Option(help="CPU threads.")] = 2,
    default_allocator: Annotated[
        bool, typer.Option("--default-allocator", help="Skip the allocator setting "
                                                       "(docs/performance.md).")] = False,
    agreement_weights: Annotated[
        Path | None, typer.Option(help="Also measure the bfloat16 agreement with these "
                                       "weights.")] = None,
):
    """Time each DGC-GNN stage at N = M points, float32 and bfloat16, with peak memory."""
    from ..performance import bench as bench_module

    check_count("--runs", runs)
    check_count("--threads", threads)
    for size in sizes or ():
        check_count("--sizes", size)
    bench_module.main(output, sizes=tuple(sizes or (256, 512, 1024)), runs=runs, threads=threads,
                      tune_allocator=not default_allocator, agreement_weights=agreement_weights)


@app.command("localization")
def localization(
    output: Annotated[Path, typer.Option(help="Folder for records, tables and plots.")] = Path(
        "outputs/benchmark"),
    shared: Annotated[
        Path | None,
        typer.Option(help="The shared data folder (default: $DGCLOC_SHARED, else ../shared "
                          "beside the checkout)."),
    ] = None,
    scene: Annotated[
        list[str] | None, typer.Option(help="Only these scenes (see docs). Repeatable.")
    ] = None,
    split: Annotated[str, typer.Option(help="validation | evaluation | all.")] = "all",
    matcher: Annotated[
        list[str] | None,
        typer.Option(help="Matchers (default: sift-nn and dgcgnn); lighterglue and xfeat-nn "
                          "run on XFeat; dgcgnn@xfeat is DGC-GNN on XFeat keypoints."),
    ] = None,
    solver: Annotated[
        list[str] | None, typer.Option(help="PnP solvers (default: opencv and pycolmap).")
    ] = None,
    folds: Annotated[
        int, typer.Option(help="Folds of every-5th hold-outs: 5 = every image a query once, "
                               "1 = the single split.")
    ] = 5,
    weights: Weights = None,
    adapt_minutes: Annotated[
        list[float] | None,
        typer.Option(help="Also DGC-GNN adapted to each fold's map (`dgcloc adapt`) for this "
                          "many minutes, as the matcher dgcgnn+adapt<N>min. Repeatable; one "
                          "run per fold, continued from budget to budget."),
    ] = None,
    adapt_steps: Annotated[
        list[int] | None,
        typer.Option(help="As --adapt-minutes with a budget of optimiser steps "
                          "(dgcgnn+adapt<N>steps): the same weights however busy the machine."),
    ] = None,
    adapt_lr: Annotated[
        float | None,
        typer.Option(help="Learning rate of those adaptations (default: dgcloc adapt's)."),
    ] = None,
    workers: common.Workers = None,
    scheduler: common.Scheduler = None,
):
    """Localize held-out photos of real captures against maps re-triangulated without them."""
    from .. import benchmark
    from ..adapt import AdaptConfig, recipe

    if adapt_lr is not None and not (adapt_minutes or adapt_steps):
        raise DgclocError("--adapt-lr is the adaptations' learning rate: give --adapt-minutes or "
                          "--adapt-steps with it")
    options = {"dgcgnn": {"weights": weights}} if weights is not None else None
    md = benchmark.main(shared or layout.shared_folder(), output, scene or (), split,
                        matcher or ("sift-nn", "dgcgnn"), solver or ("opencv", "pycolmap"),
                        options, folds, console=console, adapt_minutes=adapt_minutes or (),
                        adapt_recipe=AdaptConfig(weights=weights, train=recipe(**(
                            {} if adapt_lr is None else {"lr": adapt_lr}))),
                        adapt_steps=adapt_steps or (),
                        cluster=common.cluster_config(workers, scheduler))
    console.print(f"benchmark: {md}")
