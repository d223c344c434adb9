"""Report files: complete, parseable, linked, and written without leftovers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.image import imread
from rich.console import Console

from dgcloc.errors import DgclocError
from dgcloc.evaluation import Evaluation, QueryError
from dgcloc.report import (
    FIGURE_DPI,
    FIGURE_SIZE_IN,
    comparison_table,
    load_report,
    print_report,
    write_report,
)


def _evaluation() -> Evaluation:
    return Evaluation.from_queries(
        [
            QueryError("seq1/frame-000001.color.png", True, 1.5, 0.02, 0.03),
            QueryError("seq1/frame-000002.color.png", True, 4.0, 0.4, 0.2),
            QueryError("seq1/frame-000003.color.png", True, 0.3, 3.0, 2.5),
            QueryError.failed("seq1/frame-000004.color.png"),
        ]
    )


def test_write_report_files(tmp_path):
    ev = _evaluation()
    out = tmp_path / "run"
    paths = write_report(
        ev,
        out,
        title="chess / dgc-gnn",
        units="m",
        timings={"extract": 1.25, "match": 3.5, "pnp": 0.25},
        extra={"matcher": "dgcgnn", "n_points3d": np.int64(12345), "map": out / "model"},
    )
    assert set(paths) == {"json", "md", "png"}
    assert sorted(p.name for p in out.iterdir()) == ["error_curves.png", "report.json", "report.md"]

    img = imread(paths["png"])
    w, h = (round(s * FIGURE_DPI) for s in FIGURE_SIZE_IN)
    assert img.shape[:2] == (h, w)
    assert img.std() > 0

    record = json.loads(paths["json"].read_text())
    assert record["title"] == "chess / dgc-gnn" and record["units"] == "m"
    assert record["timings"] == {"extract": 1.25, "match": 3.5, "pnp": 0.25}
    assert record["extra"]["n_points3d"] == 12345
    assert set(record["protocols"]) == {"hloc", "gomatch"}
    assert record["hloc"]["n_localized"] == 3 and record["gomatch"]["n_queries"] == 4
    assert load_report(out) == record
    assert load_report(paths["json"]) == record
    back = Evaluation.from_dict(record)
    assert [q.name for q in back.queries] == [q.name for q in ev.queries]

    md = paths["md"].read_text()
    assert md.startswith("# chess / dgc-gnn")
    assert "](error_curves.png)" in md
    assert "(0.25 m, 2°)" in md
    assert "3 / 4" in md
    assert "frame-000004" in md and "**no**" in md
    assert "| match | 3.50 |" in md


def test_write_report_all_failed_and_no_timings(tmp_path):
    ev = Evaluation.from_queries([QueryError.failed("a"), QueryError.failed("b")])
    paths = write_report(ev, tmp_path, title="nothing localized", units="units")
    assert imread(paths["png"]).size > 0
    record = json.loads(paths["json"].read_text())
    assert record["gomatch"]["median_translation"] is None
    assert "Timings" not in paths["md"].read_text()


def test_bad_extra_writes_nothing(tmp_path):
    with pytest.raises(TypeError):
        write_report(_evaluation(), tmp_path, title="t", units="m", extra={"x": object()})
    assert list(tmp_path.iterdir()) == []


def test_load_report_errors(tmp_path):
    with pytest.raises(DgclocError, match="not found"):
        load_report(tmp_path)
    (tmp_path / "report.json").write_text("{oops")
    with pytest.raises(DgclocError, match="JSON"):
        load_report(tmp_path)


def test_print_report():
    console = Console(record=True, width=140)
    print_report(_evaluation(), title="demo", units="m", console=console, timings={"match": 2.0})
    text = console.export_text()
    assert "hloc" in text and "gomatch" in text
    assert "3 / 4" in text and "∞" in text
    assert "total" in text


def test_comparison_table():
    a = _evaluation()
    b = Evaluation.from_queries([QueryError("x", True, 1.0, 0.1, 0.1)])
    md = comparison_table({"superglue": a, "dgc|gnn": b}, units="m")
    lines = md.strip().splitlines()
    assert len(lines) == 4
    assert len({line.count(" | ") for line in lines}) == 1
    assert "dgc\\|gnn" in lines[3] and "1 / 1" in lines[3]
    assert "hloc (0.25 m, 2°)" in lines[0]
    other = Evaluation.from_queries(a.queries, [(1.0, 1.0)])
    with pytest.raises(ValueError):
        comparison_table({"a": a, "b": other}, units="m")
