"""Stage 6 — report: report.json for machines, report.md + error_curves.png for people.

Both protocols of :mod:`dgcloc.evaluation` are always shown together, so a number is
never quoted without saying how failures and translation were counted.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from dgcloc.errors import DgclocError
from dgcloc.evaluation import (
    DEFAULT_THRESHOLDS,
    METRIC_PROTOCOLS,
    Evaluation,
    ProtocolSummary,
    ThresholdsLike,
    evaluate_poses,
)
from dgcloc.io.atomic import atomic_path, write_text_atomic
from dgcloc.io.text import read_poses
from dgcloc.provenance import file_digest

JSON_NAME = "report.json"
MD_NAME = "report.md"
PNG_NAME = "error_curves.png"
FIGURE_SIZE_IN = (10.0, 4.0)
FIGURE_DPI = 100

# One line under each printed table: what its two columns are (PROTOCOL_NOTES in full).
COLUMNS_CAPTION = ("hloc: a failed query counts as failed in the statistics; gomatch: the "
                   "statistics of the localized queries only (the GoMatch/DGC-GNN code's)")
PROTOCOL_NOTES = {
    "hloc": (
        "hloc: translation error is the camera-centre distance ||C_est - C_gt||, failed or "
        "missing queries count as inf / 180 deg in medians and quantiles, and recall is the "
        "fraction of all queries with both errors strictly below the thresholds."
    ),
    "gomatch": (
        "gomatch (GoMatch / DGC-GNN code): translation error is ||t_est - t_gt|| of the "
        "world-to-camera translations, medians and quantiles cover successful queries only, "
        "and recall counts successful queries below the thresholds divided by all queries."
    ),
}


def main(
    poses: Path,
    gt: Path,
    output: Path,
    *,
    queries: Sequence[str] | None = None,
    thresholds: ThresholdsLike = DEFAULT_THRESHOLDS,
    title: str = "dgcloc report",
    units: str = "scene units",
    log: Path | None = None,
    console: Console | None = None,
) -> dict[str, Path]:
    """Evaluate a poses file against the ground truth (``queries``: only these, by default
    every image of ``gt``) and write the report files into ``output``.

    With the poses' ``log`` the report also gives the summed PnP time; a log written beside
    other poses is refused, since its numbers would describe another run.
    """
    timings = None
    if log is not None:
        pose_log = read_pose_log(log)
        if pose_log.get("poses_sha256") != file_digest(poses):
            raise DgclocError(f"this log belongs to other poses than {poses} (give the log "
                              "written beside them)", log)
        timings = {"localize": localize_time(pose_log)}
    evaluation = evaluate_poses(read_poses(poses), read_poses(gt), queries, thresholds, gt_path=gt)
    paths = write_report(evaluation, output, title=title, units=units, timings=timings)
    print_report(evaluation, title=title, units=units, console=console, timings=timings)
    return paths


def write_report(
    evaluation: Evaluation,
    out_dir: Path,
    *,
    title: str,
    units: str,
    timings: Mapping[str, float] | None = None,
    extra: Mapping[str, object] | None = None,
    notes: Sequence[str] = (),
) -> dict[str, Path]:
    """Write report.json, report.md and error_curves.png into ``out_dir``, each atomically.

    ``timings`` are seconds per pipeline stage; ``extra`` holds run facts (matcher name,
    map size, ...) and must be JSON-serialisable (numpy scalars and paths are converted).
    ``notes`` are the protocol caveats of the run (how the model was built, retrieval,
    ...), so a number is never read without them.
    """
    out_dir = Path(out_dir)
    paths = {"json": out_dir / JSON_NAME, "md": out_dir / MD_NAME, "png": out_dir / PNG_NAME}
    timings = {str(k): float(v) for k, v in (timings or {}).items()}
    notes = clean_notes(notes)
    record = {
        "title": title,
        "units": units,
        "protocols": dict(PROTOCOL_NOTES),
        "notes": notes,
        "timings": timings,
        "extra": _jsonable(dict(extra or {})),
        **evaluation.to_dict(),
    }
    text = json.dumps(_jsonable(record), indent=2, allow_nan=False) + "\n"
    _write_error_curves(evaluation, paths["png"], units=units)
    write_text_atomic(paths["json"], text)
    write_text_atomic(
        paths["md"],
        _markdown(evaluation, title, units, timings, record["extra"], notes, PNG_NAME),
    )
    return paths


def clean_notes(notes: Sequence[str] | str) -> list[str]:
    """Notes as a list of non-empty one-line strings; a lone string is one note, not letters."""
    if isinstance(notes, str):
        notes = [notes]
    cleaned = [" ".join(str(n).split()) for n in notes]
    return [n for n in cleaned if n]


def load_report(path: Path) -> dict:
    """Read a report.json (or the directory holding one); ``Evaluation.from_dict`` accepts it."""
    path = Path(path)
    if path.is_dir():
        path = path / JSON_NAME
    record = _read_json(path, "report")
    if not isinstance(record, dict):
        raise DgclocError("not a dgcloc report (expected a JSON object)", path)
    return record


def read_pose_log(path: Path) -> dict:
    """Read and check a poses_log.json (``localize.write_pose_outputs``), so a wrong file
    stops with one line instead of a traceback wherever the log is used."""
    path = Path(path)
    log = _read_json(path, "pose log")
    if not isinstance(log, dict):
        raise DgclocError("not a pose log (expected a JSON object with pnp and queries)", path)
    for key, kind, article in (("pnp", dict, "an object"), ("queries", list, "a list")):
        if key not in log:
            raise DgclocError(f"not a pose log (no {key!r} entry)", path)
        if not isinstance(log[key], kind):
            raise DgclocError(f"{key!r} must be {article} in a pose log", path)
    for i, q in enumerate(log["queries"], 1):
        if not isinstance(q, dict):
            raise DgclocError(f"query entry {i} is not an object", path)
        name = q.get("name")
        if not isinstance(name, str) or not name:
            raise DgclocError(f"query entry {i} has no image name", path)
        t = q.get("time_s")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 <= t < math.inf:
            raise DgclocError(f"query {name!r} has no valid time_s (seconds, >= 0)", path)
    return log


def localize_time(log: Mapping[str, object]) -> float:
    """Summed PnP seconds of a :func:`read_pose_log` log: the localize stage's own time."""
    return float(sum(q["time_s"] for q in log["queries"]))


def _read_json(path: Path, what: str) -> object:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DgclocError(f"{what} not found", path) from None
    except IsADirectoryError:
        raise DgclocError(f"{what} is a folder, expected a JSON file", path) from None
    except UnicodeDecodeError:
        raise DgclocError("not valid JSON (not UTF-8 text)", path) from None
    except OSError as e:
        raise DgclocError(f"cannot read {what} ({e.strerror or 'read error'})", path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DgclocError(f"not valid JSON ({e.msg} at line {e.lineno})", path) from None
    except RecursionError:
        raise DgclocError("not valid JSON (nested too deeply)", path) from None


def print_report(
    evaluation: Evaluation,
    *,
    title: str,
    units: str,
    console: Console | None = None,
    timings: Mapping[str, float] | None = None,
    notes: Sequence[str] = (),
) -> None:
    """Print both protocols (and the stage timings) as rich tables, then the protocol notes."""
    console = console or Console()
    table = Table(title=escape(title), caption=COLUMNS_CAPTION, caption_justify="left")
    table.add_column("metric")
    for p in METRIC_PROTOCOLS:
        table.add_column(p, justify="right")
    for label, values in _summary_rows(evaluation, units):
        table.add_row(escape(label), *values)
    console.print(table)
    if timings:
        t_table = Table(title="timings")
        t_table.add_column("stage")
        t_table.add_column("seconds", justify="right")
        for stage, seconds in timings.items():
            t_table.add_row(escape(str(stage)), f"{float(seconds):.2f}")
        t_table.add_row("total", f"{sum(float(s) for s in timings.values()):.2f}")
        console.print(t_table)
    notes = clean_notes(notes)
    if notes:
        console.print("protocol notes:", markup=False)
        for note in notes:
            console.print(f"  - {note}", markup=False, highlight=False)


def comparison_table(
    rows: Mapping[str, Evaluation], units: str, protocols: Sequence[str] = METRIC_PROTOCOLS
) -> str:
    """Markdown table comparing several runs (e.g. two matchers) on the same thresholds."""
    if not rows:
        raise ValueError("nothing to compare")
    thresholds = next(iter(rows.values())).thresholds
    for name, ev in rows.items():
        if ev.thresholds != thresholds:
            raise ValueError(f"{name!r} uses other recall thresholds than {next(iter(rows))!r}")
    header = ["run", "localized"]
    for p in protocols:
        header += [f"{p} median t ({units})", f"{p} median R"]
        header += [f"{p} {t.label(units)}" for t in thresholds]
    lines = [_md_row(header), _md_row(["---"] + ["---:"] * (len(header) - 1))]
    for name, ev in rows.items():
        cells = [_md_escape(name), f"{ev.hloc.n_localized} / {ev.hloc.n_queries}"]
        for p in protocols:
            s = ev.summary(p)
            cells += [_fmt(s.median_translation), _fmt_deg(s.median_rotation_deg)]
            cells += [_fmt_pct(s.recall[t]) for t in thresholds]
        lines.append(_md_row(cells))
    return "\n".join(lines) + "\n"


def _summary_rows(evaluation: Evaluation, units: str) -> list[tuple[str, list[str]]]:
    summaries: list[ProtocolSummary] = [evaluation.summary(p) for p in METRIC_PROTOCOLS]
    rows = [
        ("localized", [f"{s.n_localized} / {s.n_queries}" for s in summaries]),
        (f"median t ({units})", [_fmt(s.median_translation) for s in summaries]),
        ("median R", [_fmt_deg(s.median_rotation_deg, s.median_translation)
                      for s in summaries]),
        (
            f"t quantiles 25/50/75 % ({units})",
            [" / ".join(_fmt(x) for x in s.translation_quantiles) for s in summaries],
        ),
        (
            "R quantiles 25/50/75 %",
            [" / ".join(_fmt_deg(r, t) for r, t in zip(s.rotation_quantiles,
                                                       s.translation_quantiles, strict=True))
             for s in summaries],
        ),
    ]
    for t in evaluation.thresholds:
        rows.append((f"recall {t.label(units)}", [_fmt_pct(s.recall[t]) for s in summaries]))
    return rows


def _markdown(
    evaluation: Evaluation,
    title: str,
    units: str,
    timings: Mapping[str, float],
    extra: Mapping[str, object],
    notes: Sequence[str],
    png_name: str,
) -> str:
    out = [f"# {title}", ""]
    out += [
        f"Translation errors and thresholds are in **{units}**; rotation in degrees. Recall "
        "needs both errors strictly below the thresholds.",
        "",
    ]
    out += [f"- {note}" for note in PROTOCOL_NOTES.values()]
    if notes:
        out += ["", "## Protocol notes", ""]
        out += [f"- {_md_escape(note)}" for note in notes]
    out += ["", "## Summary", ""]
    out.append(_md_row(["metric", *METRIC_PROTOCOLS]))
    out.append(_md_row(["---", *(["---:"] * len(METRIC_PROTOCOLS))]))
    out += [_md_row([label, *values]) for label, values in _summary_rows(evaluation, units)]
    out += ["", f"![cumulative error curves]({png_name})", ""]
    if extra:
        out += ["## Run", "", _md_row(["key", "value"]), _md_row(["---", "---"])]
        out += [
            _md_row([_md_escape(str(k)), _md_escape(v if isinstance(v, str) else json.dumps(v))])
            for k, v in extra.items()
        ]
        out.append("")
    if timings:
        total = sum(timings.values())
        out += ["## Timings", "", _md_row(["stage", "seconds", "share"])]
        out.append(_md_row(["---", "---:", "---:"]))
        for stage, seconds in timings.items():
            share = _fmt_pct(seconds / total) if total > 0 else "–"
            out.append(_md_row([_md_escape(stage), f"{seconds:.2f}", share]))
        out += [_md_row(["**total**", f"**{total:.2f}**", ""]), ""]
    out += ["## Per query", ""]
    out.append(
        _md_row(["query", "localized", "R (°)", f"centre err ({units})", f"t err ({units})"])
    )
    out.append(_md_row(["---", "---", "---:", "---:", "---:"]))
    for q in evaluation.queries:
        out.append(
            _md_row(
                [
                    _md_escape(q.name),
                    "yes" if q.localized else "**no**",
                    _fmt(q.rotation_deg) if q.localized else "–",
                    _fmt(q.center_error) if q.localized else "–",
                    _fmt(q.translation_error) if q.localized else "–",
                ]
            )
        )
    return "\n".join(out) + "\n"


def _write_error_curves(evaluation: Evaluation, path: Path, *, units: str) -> None:
    """Cumulative error curves over all queries, so failures keep a curve below 100 %."""
    n = len(evaluation.queries)
    ok = [q for q in evaluation.queries if q.localized]
    translation = {
        "hloc (camera centre)": [q.center_error for q in ok],
        "gomatch (t vector)": [q.translation_error for q in ok],
    }
    rotation = {"hloc": [q.rotation_deg for q in ok], "gomatch": [q.rotation_deg for q in ok]}
    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI, layout="constrained")
    ax_t, ax_r = fig.subplots(1, 2)
    _plot_cdf(ax_t, translation, n, ["-", "--"])
    _plot_cdf(ax_r, rotation, n, ["-", "--"])
    t_values = [e for v in translation.values() for e in v]
    if _use_log(t_values):
        ax_t.set_xscale("log")
    for th in sorted({t.translation for t in evaluation.thresholds}):
        ax_t.axvline(th, color="0.6", linestyle=":", linewidth=0.8)
    for th in sorted({t.rotation_deg for t in evaluation.thresholds}):
        ax_r.axvline(th, color="0.6", linestyle=":", linewidth=0.8)
    ax_t.set_xlabel(f"translation error ({units})")
    ax_t.set_title("translation error")
    ax_r.set_xlabel("rotation error (°)")
    ax_r.set_title("rotation error (same in both protocols)")
    localized = 100.0 * len(ok) / n if n else 0.0
    for ax in (ax_t, ax_r):
        ax.set_ylabel("queries with smaller error (%)")
        ax.set_ylim(0, 102)
        ax.axhline(100, color="0.8", linewidth=0.8)
        ax.axhline(
            localized,
            color="tab:red",
            linestyle="-.",
            linewidth=0.8,
            label=f"localized: {len(ok)}/{n}",
        )
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=FIGURE_DPI)


def _plot_cdf(ax, curves: Mapping[str, list[float]], n: int, styles: list[str]) -> None:
    """Step curves of the share of all ``n`` queries below each error."""
    finite = [e for v in curves.values() for e in v if math.isfinite(e)]
    x_max = max(finite) * 1.05 if finite and max(finite) > 0 else 1.0
    for (label, values), style in zip(curves.items(), styles, strict=False):
        e = np.sort(np.asarray([v for v in values if math.isfinite(v)], dtype=float))
        y = 100.0 * np.arange(1, e.size + 1) / n if n else np.zeros(e.size)
        x = np.r_[0.0, e, max(x_max, e[-1] if e.size else 0.0)]
        y = np.r_[0.0, y, y[-1] if y.size else 0.0]
        ax.step(x, y, where="post", linestyle=style, label=label)
    if not _use_log(finite):
        ax.set_xlim(0, x_max)


def _use_log(values: Sequence[float]) -> bool:
    finite = [v for v in values if math.isfinite(v)]
    return bool(finite) and min(finite) > 0 and max(finite) / min(finite) > 10


def _jsonable(obj: object) -> object:
    """Plain-JSON copy: numpy scalars/arrays to Python, paths to str, non-finite to null."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    raise TypeError(f"cannot write {type(obj).__name__} to report.json")


def _fmt(x: float) -> str:
    """A statistic of errors: "failed" where the hloc protocol's failures (∞) reach it."""
    if math.isnan(x):
        return "–"
    if math.isinf(x):
        return "failed"
    return f"{x:.4g}"


def _fmt_deg(x: float, translation: float = 0.0) -> str:
    """A rotation statistic; "failed" where the paired translation statistic is a failure's
    (failures count as 180°, which would read as a real error)."""
    if math.isinf(translation):
        return "failed"
    return _fmt(x) if not math.isfinite(x) else f"{x:.3g}°"


def _fmt_pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100.0 * x:.1f} %"


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _md_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"
