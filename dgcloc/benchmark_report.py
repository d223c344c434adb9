"""Tables and plots of the localization benchmark (``benchmark.md``, ``benchmark.png``)."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rich.console import Console

from .benchmark_records import (
    PRECISION_THRESHOLD,
    THRESHOLDS,
    QueryRecord,
    RunRecord,
    accepted,
    summarize,
    within,
)
from .io.atomic import atomic_path, write_text_atomic
from .verification import ADAPTED, VerifyConfig, default_for

# Each run's matcher default (None) and no verification.
RULES: dict[str, VerifyConfig | None] = {"verified (default)": None,
                                         "every pose": VerifyConfig(enabled=False)}


def rule_for(matcher: str, rule: VerifyConfig | None) -> VerifyConfig:
    return default_for(matcher) if rule is None else rule


def pooled(runs: Sequence[RunRecord], verify: VerifyConfig | None) -> dict:
    """One summary over the queries of several scenes (errors are relative to each depth);
    ``verify`` None = the matcher's default rule."""
    queries = [q for r in runs for q in r.queries]
    merged = RunRecord("+".join(r.scene for r in runs), runs[0].split if runs else "",
                       runs[0].matcher if runs else "", runs[0].solver if runs else "", 1.0,
                       queries)
    return summarize(merged, rule_for(merged.matcher, verify))


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.0f} %"


def _row(s: dict) -> str:
    t = "∞" if not np.isfinite(s["median_translation_rel"]) else \
        f"{100 * s['median_translation_rel']:.2f} %"
    recall = " | ".join(_pct(s[f"recall@{a:g},{b:g}"]) for a, b in THRESHOLDS)
    return (f"| {s['scene']} | {s['accepted']}/{s['queries']} | {recall} | {t} / "
            f"{s['median_rotation_deg']:.2f}° | {_pct(s['precision'])} | {s['wrong_accepted']} | "
            f"{_seconds(s['extract_per_query_s'])} | {s['time_per_query_s']:.2f} s | "
            f"{_megabytes(s['map_mb'])} |")


def _seconds(x: float) -> str:
    return "–" if x != x else f"{x:.2f} s"


def _megabytes(x: float) -> str:
    return "–" if x != x else f"{x:.2f} MB"


HEADER = ("| scene | accepted | recall (1 %, 2°) | recall (5 %, 10°) | median t (% depth) / R | "
          "precision | wrong accepted | extract / query | match + PnP / query | map size |\n"
          "|---|---|---|---|---|---|---|---|---|---|")


def tables(records: Sequence[RunRecord]) -> str:
    """Markdown: a summary per split, then one table per run (matcher × solver)."""
    runs = sorted({(r.matcher, r.solver) for r in records})
    out = []
    for split in ("evaluation", "validation"):
        chosen = [r for r in records if r.split == split]
        if not chosen:
            continue
        out.append(f"## Summary, {split} scenes ({', '.join(sorted({r.scene for r in chosen}))})"
                   "\n\nQueries of all scenes pooled; errors relative to each scene's depth.\n")
        out.append("| run | output | accepted | recall (1 %, 2°) | recall (5 %, 10°) | "
                   "median t / R | precision | wrong accepted |\n|---|---|---|---|---|---|---|---|")
        for matcher, solver in runs:
            group = [r for r in chosen if (r.matcher, r.solver) == (matcher, solver)]
            for label, rule in RULES.items():
                s = pooled(group, rule)
                cells = _row(s).split(" | ")
                out.append(f"| {matcher}, {solver} | {label} | " + " | ".join(cells[1:-3]) + " |")
        out.append("")
    for matcher, solver in runs:
        for label, rule in RULES.items():
            out.append(f"### {matcher}, {solver}: {label}\n\n{HEADER}")
            for r in records:
                if (r.matcher, r.solver) == (matcher, solver):
                    out.append(_row(summarize(r, rule_for(r.matcher, rule))))
            out.append("")
    return "\n".join(out)


def solver_table(records: Sequence[RunRecord]) -> str:
    """Markdown: per scene and matcher, the median camera-centre error of every estimated pose
    with OpenCV and with pycolmap on the same matches, and their ratio."""
    every = VerifyConfig(enabled=False)
    medians = {(r.split, r.scene, r.matcher, r.solver):
               summarize(r, every)["median_translation_rel"] for r in records}
    out = ["| split | scene | matcher | opencv | pycolmap | opencv / pycolmap |",
           "|---|---|---|---|---|---|"]
    for split, scene, matcher in sorted({k[:3] for k in medians}):
        opencv, colmap = (medians.get((split, scene, matcher, s)) for s in ("opencv", "pycolmap"))
        if opencv is None or colmap is None:
            continue
        cells = ["∞" if not np.isfinite(x) else f"{100 * x:.2f} %" for x in (opencv, colmap)]
        if not (np.isfinite(opencv) and np.isfinite(colmap)):
            ratio = "–"
        else:
            ratio = f"{opencv / colmap:.2f}" if colmap > 0 else "–"
            if min(opencv, colmap) > PRECISION_THRESHOLD[0]:
                ratio += " (both medians wrong poses)"
        out.append(f"| {split} | {scene} | {matcher} | {cells[0]} | {cells[1]} | {ratio} |")
    return "\n".join(out)


def adaptation_table(records: Sequence[RunRecord]) -> str:
    """Markdown: per split, solver and output, each scene's queries within (1 %, 2°) for the
    zero-shot DGC-GNN and every adapted budget; the mean recall over scenes and the largest
    loss of one scene against zero-shot (the adaptation issue's acceptance measure)."""
    labels = sorted({r.matcher for r in records if ADAPTED in r.matcher},
                    key=lambda m: (m.endswith("steps"), float(re.sub(r"[^0-9.]", "", m) or 0)))
    if not labels:
        return ""
    columns = ["dgcgnn", *labels]
    strict = THRESHOLDS[0]
    out = []
    for split in ("evaluation", "validation"):
        for solver in sorted({r.solver for r in records}):
            for output, rule in RULES.items():
                runs = {(r.scene, r.matcher): r for r in records
                        if (r.split, r.solver) == (split, solver) and r.matcher in columns}
                scenes = sorted({scene for scene, _ in runs})
                if not scenes:
                    continue
                out.append(f"#### {split}, {solver}, {output}\n\n| scene | "
                           + " | ".join(columns) + " |\n|---|" + "---|" * len(columns))
                good = {}
                for scene in scenes:
                    cells = []
                    for m in columns:
                        r = runs.get((scene, m))
                        if r is None:
                            cells.append("–")
                            continue
                        verify = rule_for(m, rule)
                        n = sum(1 for q in r.queries if accepted(q, verify) and within(q, strict))
                        good[scene, m] = (n, len(r.queries))
                        cells.append(f"{n}/{len(r.queries)}")
                    out.append(f"| {scene} | " + " | ".join(cells) + " |")
                means, worst = [], []
                for m in columns:
                    rates = [good[s, m][0] / good[s, m][1] for s in scenes if (s, m) in good]
                    means.append(f"{100 * np.mean(rates):.0f} %" if rates else "–")
                    losses = [good[s, "dgcgnn"][0] - good[s, m][0] for s in scenes
                              if (s, m) in good and (s, "dgcgnn") in good]
                    worst.append(str(max(losses)) if losses and m != "dgcgnn" else "–")
                out.append("| mean recall over scenes | " + " | ".join(means) + " |")
                out.append("| largest loss of one scene (queries) | " + " | ".join(worst)
                           + " |\n")
    return "\n".join(out)


def plot(records: Sequence[RunRecord], path: Path) -> None:
    """Cumulative relative translation error of the evaluation queries, every pose and verified."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), dpi=100)
    axes = fig.subplots(1, 2)
    runs = sorted({(r.matcher, r.solver) for r in records})
    for ax, (label, rule) in zip(axes, RULES.items(), strict=True):
        drawn = False
        for matcher, solver in runs:
            qs: list[QueryRecord] = [q for r in records if r.split == "evaluation"
                                     and (r.matcher, r.solver) == (matcher, solver)
                                     for q in r.queries]
            if not qs:
                continue
            errors = np.sort([100 * q.translation_rel
                              if accepted(q, rule_for(matcher, rule)) else np.inf for q in qs])
            ax.step(errors, np.arange(1, len(errors) + 1) / len(errors), where="post",
                    label=f"{matcher}, {solver}")
            drawn = True
        ax.set_xscale("log")
        ax.set_xlim(0.01, 100)
        ax.set_ylim(0, 1)
        ax.axvline(1, color="grey", lw=0.8, ls="--")
        ax.axvline(5, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("camera-centre error (% of scene depth)")
        ax.set_ylabel("fraction of evaluation queries")
        ax.set_title(label)
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def write_report(records: Sequence[RunRecord], output: Path,
                 console: Console | None = None) -> Path:
    """``benchmark.md`` (tables), ``benchmark.png`` (curves), ``summary.json``; returns the md."""
    output = Path(output)
    md = output / "benchmark.md"
    text = "# Localization benchmark\n\n" + tables(records)
    if {r.solver for r in records} >= {"opencv", "pycolmap"}:
        text += ("\n## OpenCV against pycolmap\n\nMedian camera-centre error of every estimated "
                 "pose (% of depth), same matches.\n\n" + solver_table(records) + "\n")
    adapted = adaptation_table(records)
    if adapted:
        text += ("\n## Scene adaptation against zero-shot\n\nQueries within (1 %, 2°) per "
                 "scene; each output's rule (verified: the matcher's, adapted weights' own).\n\n"
                 + adapted + "\n")
    write_text_atomic(md, text)
    plot(records, output / "benchmark.png")
    summary = [{**summarize(r, rule_for(r.matcher, rule)), "output": label} for r in records
               for label, rule in RULES.items()]
    write_text_atomic(output / "summary.json", json.dumps(summary, indent=1, default=str))
    if console is not None:
        console.print(text, highlight=False, markup=False)
    return md


__all__ = ["adaptation_table", "plot", "pooled", "solver_table", "tables", "within", "write_report"]
