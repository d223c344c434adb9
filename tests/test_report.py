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
    localize_time,
    print_report,
    read_pose_log,
    write_report,
)
from dgcloc.scenes_report import is_metres, write_scenes_report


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
    assert "3 / 4" in text and "∞" not in text and "180°" not in text
    # 1 of 4 failed: the 75 % quantiles are a failure's, shown as such; the columns explained
    assert "/ failed" in text and "hloc: a failed query counts as failed" in text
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


def test_write_report_notes(tmp_path):
    notes = ["model triangulated by dgcloc, not comparable to hloc", "", "merge after match"]
    paths = write_report(_evaluation(), tmp_path, title="t", units="m", notes=notes)
    record = json.loads(paths["json"].read_text())
    assert record["notes"] == [notes[0], notes[2]]
    md = paths["md"].read_text()
    section = md.split("## Protocol notes\n\n", 1)[1].split("\n\n", 1)[0]
    assert section.splitlines() == [f"- {notes[0]}", f"- {notes[2]}"]
    # A lone string is one note, not one note per letter.
    one = write_report(_evaluation(), tmp_path / "one", title="t", units="m", notes="retrieval")
    assert json.loads(one["json"].read_text())["notes"] == ["retrieval"]
    none = write_report(_evaluation(), tmp_path / "none", title="t", units="m")
    assert json.loads(none["json"].read_text())["notes"] == []
    assert "Protocol notes" not in none["md"].read_text()


def test_print_report_notes_are_plain_text():
    console = Console(record=True, width=140)
    print_report(_evaluation(), title="demo [x]", units="m", console=console,
                 notes=["DGC-GNN [paper] uses SuperPoint"])
    text = console.export_text()
    assert "demo [x]" in text
    assert "- DGC-GNN [paper] uses SuperPoint" in text


def test_load_report_not_an_object(tmp_path):
    (tmp_path / "report.json").write_text("[1, 2]")
    with pytest.raises(DgclocError, match="expected a JSON object"):
        load_report(tmp_path)


def _pose_log(**changes) -> dict:
    log = {
        "pnp": {"solver": "opencv"},
        "queries": [{"name": "a.jpg", "time_s": 0.25}, {"name": "b.jpg", "time_s": 0.5}],
    }
    log.update(changes)
    return log


def test_read_pose_log(tmp_path):
    path = tmp_path / "poses_log.json"
    path.write_text(json.dumps(_pose_log()))
    log = read_pose_log(path)
    assert [q["name"] for q in log["queries"]] == ["a.jpg", "b.jpg"]
    assert localize_time(log) == pytest.approx(0.75)
    path.write_text(json.dumps(_pose_log(queries=[])))
    assert localize_time(read_pose_log(path)) == 0.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "pose log not found"),
        ("pnp: 1", "not valid JSON"),
        ("[]", "not a pose log"),
        (json.dumps({"pnp": {}}), "no 'queries' entry"),
        (json.dumps({"queries": []}), "no 'pnp' entry"),
        (json.dumps(_pose_log(pnp=[])), "'pnp' must be an object"),
        (json.dumps(_pose_log(queries={"a.jpg": 1})), "'queries' must be a list"),
        (json.dumps(_pose_log(queries=[3])), "query entry 1 is not an object"),
        (json.dumps(_pose_log(queries=[{"time_s": 1.0}])), "query entry 1 has no image name"),
        (json.dumps(_pose_log(queries=[{"name": "a.jpg"}])), "'a.jpg' has no valid time_s"),
        (json.dumps(_pose_log(queries=[{"name": "a", "time_s": "1"}])), "no valid time_s"),
        (json.dumps(_pose_log(queries=[{"name": "a", "time_s": -1}])), "no valid time_s"),
        ('{"pnp": {}, "queries": [{"name": "a", "time_s": Infinity}]}', "no valid time_s"),
    ],
)
def test_read_pose_log_errors(tmp_path, text, message):
    path = tmp_path / "poses_log.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(DgclocError, match=message) as info:
        read_pose_log(path)
    assert info.value.path == path
    assert "\n" not in str(info.value)


def test_read_pose_log_folder(tmp_path):
    with pytest.raises(DgclocError, match="is a folder"):
        read_pose_log(tmp_path)


def _run(tmp_path, name: str, units: str, notes=()) -> object:
    workdir = tmp_path / name
    write_report(_evaluation(), workdir, title=name, units=units, notes=notes)
    return workdir


def _table(md: str) -> list[str]:
    """Header, dgcloc hloc and gomatch rows and the next row of the comparison table."""
    return [line for line in md.splitlines() if line.startswith("| ")][:4]


def test_is_metres():
    assert all(is_metres(u) for u in ("m", "meters", "Metres", " metre "))
    assert not any(is_metres(u) for u in ("scene units", "cm", "mm", ""))


def test_scenes_report_metric_scenes_in_cm(tmp_path):
    runs = {"chess": _run(tmp_path, "chess", "m"), "fire": _run(tmp_path, "fire", "meters")}
    md = write_scenes_report(runs, tmp_path / "rep", pictures_per_scene=0).read_text()
    assert md.splitlines()[2] == "Median translation (cm) / rotation (°) per scene."
    header, hloc, gomatch, _ = _table(md)
    assert header == "| method | chess | fire |"
    # hloc median centre error 1.7 m, gomatch median t error 0.2 m.
    assert hloc == "| dgcloc (hloc protocol) | 170.0 / 2.75 | 170.0 / 2.75 |"
    assert gomatch == "| dgcloc (gomatch protocol) | 20.0 / 1.50 | 20.0 / 1.50 |"
    assert "(0.25 m, 2°) 25.0 %" in md


def test_scenes_report_scene_units_and_mixed(tmp_path):
    sfm = _run(tmp_path, "sfm", "scene units", notes=["model triangulated by dgcloc"])
    md = write_scenes_report({"sfm": sfm}, tmp_path / "one", pictures_per_scene=0).read_text()
    assert md.splitlines()[2] == "Median translation (scene units) / rotation (°) per scene."
    assert "| dgcloc (hloc protocol) | 1.7 / 2.75 |" in md
    assert "| dgcloc (gomatch protocol) | 0.2 / 1.50 |" in md
    assert "cm" not in md
    assert "(0.25 scene units, 2°)" in md
    assert "- **sfm**: model triangulated by dgcloc" in md

    reference = tmp_path / "paper.json"
    reference.write_text(json.dumps({"DGC-GNN": {"chess": "1 / 0.5", "sfm": "2 / 0.3"}}))
    runs = {"chess": _run(tmp_path, "chess", "m", notes=["merge after match"]), "sfm": sfm}
    rep = write_scenes_report(runs, tmp_path / "mixed", reference=reference, pictures_per_scene=0)
    md = rep.read_text()
    assert "each column names its translation unit" in md.splitlines()[2]
    header, hloc, gomatch, ref = _table(md)
    assert header == "| method | chess (cm) | sfm (scene units) |"
    assert hloc == "| dgcloc (hloc protocol) | 170.0 / 2.75 | 1.7 / 2.75 |"
    assert ref == "| DGC-GNN (reported) | 1 / 0.5 | 2 / 0.3 |"
    assert "compare only with scenes in metres" in md
    notes = md.split("## Protocol notes\n\n", 1)[1].split("\n\n", 1)[0].splitlines()
    assert notes == ["- **chess**: merge after match", "- **sfm**: model triangulated by dgcloc"]
    assert "(0.25 m, 2°)" in md and "(0.25 scene units, 2°)" in md
    summary = json.loads((tmp_path / "mixed" / "scenes.json").read_text())
    assert summary["chess"] == {"units": "m", "hloc": pytest.approx(1.7), "gomatch": 0.2}
    assert summary["sfm"]["units"] == "scene units"


def test_scenes_json_is_strict(tmp_path):
    run = tmp_path / "failed"
    write_report(Evaluation.from_queries([QueryError.failed("a")]), run, title="t", units="m")
    write_scenes_report({"failed": run}, tmp_path / "rep", pictures_per_scene=0)
    text = (tmp_path / "rep" / "scenes.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text)["failed"] == {"units": "m", "hloc": None, "gomatch": None}


def test_scenes_report_bad_inputs(tmp_path):
    run = _run(tmp_path, "chess", "m")
    reference = tmp_path / "paper.json"
    for text, message in (("{oops", "not valid JSON"), ('["a"]', "must look like")):
        reference.write_text(text)
        with pytest.raises(DgclocError, match=message):
            write_scenes_report({"chess": run}, tmp_path / "rep", reference=reference)
    with pytest.raises(DgclocError, match="reference rows not found"):
        write_scenes_report({"chess": run}, tmp_path / "rep", reference=tmp_path / "nope.json")
    record = json.loads((run / "report.json").read_text())
    (run / "report.json").write_text(json.dumps({**record, "notes": "x", "units": 3}))
    with pytest.raises(DgclocError, match="'units'"):
        write_scenes_report({"chess": run}, tmp_path / "rep")
    (run / "report.json").write_text(json.dumps({**record, "thresholds": [{"translation": 1}]}))
    with pytest.raises(DgclocError, match="no 'rotation_deg' entry") as info:
        write_scenes_report({"chess": run}, tmp_path / "rep")
    assert info.value.path == run / "report.json"
