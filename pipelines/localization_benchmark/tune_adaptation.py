"""Choose the scene-adaptation recipe on the localization benchmark's validation scenes only.

    python pipelines/localization_benchmark/tune_adaptation.py run [--recipe NAME ...]
    python pipelines/localization_benchmark/tune_adaptation.py table

``run`` adapts the shipped weights to every validation fold map with each recipe of
:data:`RECIPES` (one change at a time from ``base``, the issue's first try) for a budget of
optimiser *steps* — the same weights whether or not the machine is busy, so two recipes may run
side by side with ``--threads 1`` — and localizes the fold's queries with the adapted and the
zero-shot weights (``dgcloc benchmark localization --split validation --adapt-steps N``). The
evaluation scenes are never run. ``table`` prints, per recipe, the recall of every pose at
(1 % of depth, 2°) with both solvers, the median error and the wrong poses that the shipped
verification rule would accept.

Choice rule (docs/model_card.md, "Scene adaptation"): the recipe with the most queries within
(1 %, 2°) over both solvers; a variant replaces ``base`` only when it gains at least one query
over it, ties go to the lower median error.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dgcloc import benchmark, layout
from dgcloc.adapt import AdaptConfig, recipe
from dgcloc.benchmark_records import load_records, merge_folds
from dgcloc.benchmark_report import pooled
from dgcloc.verification import VerifyConfig

LATER_LAYERS = ("transport_cost", "pos_encoder", "color_encoder", "global_graph", "init_layers")
# The first try, written out (dgcloc.adapt.RECIPE is the recipe this tuning chose).
BASE = {"loss": "balanced", "lr": 1e-4, "batch_size": 8, "outlier_rate": (0.5, 1.0),
        "freeze": [], "pairs_per_image": 3}
RECIPES: dict[str, dict] = {name: {**BASE, **change} for name, change in {
    "base": {},
    "reference-loss": {"loss": "reference"},
    "lr-3e-4": {"lr": 3e-4},
    "later-layers": {"freeze": LATER_LAYERS},  # only cluster attention and classifier adapt
    "outliers-0-1": {"outlier_rate": (0.0, 1.0)},
    "natural": {"outlier_rate": None},  # the pairs as they are, as localization sees them
    "pairs-1": {"pairs_per_image": 1},
}.items()}


def run(output: Path, recipes: list[str], steps: int, folds: int, threads: int | None,
        shared: Path | None) -> None:
    for name in recipes:
        train = dict(RECIPES[name])
        pairs = train.pop("pairs_per_image")
        conf = AdaptConfig(pairs_per_image=pairs, train=recipe(num_threads=threads, **train))
        print(f"recipe {name}: {conf}")
        benchmark.main(shared or layout.shared_folder(), output / name, split="validation",
                       matcher_names=("dgcgnn",), folds=folds, adapt_recipe=conf,
                       adapt_steps=[steps], scene_cache=output / "scenes")


def _score(runs) -> dict:
    """Queries within (1 %, 2°) and the median error (% of depth) of every pose, and the wrong
    poses the matcher's verification rule accepts, pooled over scenes (benchmark_report.pooled,
    the benchmark's own scoring)."""
    every, verified = pooled(runs, VerifyConfig(enabled=False)), pooled(runs, None)
    n = every["queries"]
    return {"good": round(every["recall@0.01,2"] * n), "queries": n,
            "median": 100 * every["median_translation_rel"],
            "wrong_accepted": verified["wrong_accepted"]}


def table(output: Path) -> str:
    """Markdown: zero-shot once, then every recipe's adapted runs; the ranking and the choice
    (made only when every recipe has run on the same queries)."""
    rows = ["| recipe | solver | within (1 %, 2°) | median error (% of depth) | "
            "wrong poses the rule accepts |", "|---|---|---|---|---|"]
    totals, zero_shot = {}, None
    for path in sorted(output.glob("*/records.json")):
        runs = merge_folds(load_records(path))
        for matcher in sorted({r.matcher for r in runs}):
            adapted = "+" in matcher
            if not adapted and zero_shot is not None:
                continue
            label = path.parent.name if adapted else "zero-shot"
            for solver in sorted({r.solver for r in runs}):
                s = _score([r for r in runs if (r.matcher, r.solver) == (matcher, solver)])
                rows.append(f"| {label} | {solver} | {s['good']}/{s['queries']} | "
                            f"{s['median']:.2f} | {s['wrong_accepted']} |")
                if adapted:
                    total = totals.setdefault(label, {"good": 0, "queries": 0, "medians": []})
                    total["good"] += s["good"]
                    total["queries"] += s["queries"]
                    total["medians"].append(s["median"])
            zero_shot = zero_shot or (None if adapted else label)
    ranked = sorted(totals.items(),
                    key=lambda kv: (-kv[1]["good"], float(np.mean(kv[1]["medians"]))))
    rows.append("")
    rows += [f"{name}: {t['good']}/{t['queries']} within (1 %, 2°) over both solvers, mean "
             f"median error {np.mean(t['medians']):.2f} %" for name, t in ranked]
    complete = len({t["queries"] for t in totals.values()}) == 1
    if "base" in totals and complete:
        name, best = ranked[0]
        rows.append(f"chosen: {name if best['good'] >= totals['base']['good'] + 1 else 'base'}")
    elif totals:
        rows.append("no choice yet: the recipes have not all run on the same queries")
    text = "\n".join(rows)
    print(text)
    return text


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("run", "table"))
    parser.add_argument("--output", type=Path, default=Path("outputs/tune_adaptation"))
    parser.add_argument("--recipe", action="append", choices=sorted(RECIPES),
                        help="recipes to run (repeatable; default all)")
    parser.add_argument("--steps", type=int, default=30,
                        help="optimiser steps per fold map (30 ≈ 2 min on 2 cores)")
    parser.add_argument("--folds", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--shared", type=Path, default=None)
    args = parser.parse_args()
    if args.command == "run":
        run(args.output, args.recipe or list(RECIPES), args.steps, args.folds, args.threads,
            args.shared)
    table(args.output)
