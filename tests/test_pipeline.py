"""End-to-end runs on real photos (marked slow; CI runs them too)."""

import json
import re

import matplotlib.image as mpimg
import numpy as np
import pytest
from conftest import shared_path

from dgcloc import demo
from dgcloc.io.text import read_pairs, read_poses
from dgcloc.pipeline import RunConfig, run
from dgcloc.scenes_report import write_scenes_report
from dgcloc.verification import VerifyConfig

# 01.jpg's SIFT pose (18 inliers, 4 % of the scene depth off) is refused by the default
# verification; these tests are about the stages, so they accept every estimated pose.
EVERY_POSE = RunConfig(verify=VerifyConfig(enabled=False))


@pytest.mark.slow
def test_generic_scene_holdout_run_and_stage_reuse(tmp_path):
    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    work = tmp_path / "work"
    out = run(work, root / "images", root / "reconstruction", holdout=["01.jpg"], progress=False,
              conf=EVERY_POSE)
    poses = read_poses(out.poses)
    assert list(poses) == ["01.jpg"]
    report = json.loads(out.report.read_text())
    q = report["queries"][0]
    assert q["localized"] and q["rotation_deg"] < 2.0
    for name in ("report.md", "error_curves.png", "poses_log.json", "map.h5"):
        assert (work / name).exists()
    stamp = (work / "matches-sift-nn.h5").stat().st_mtime_ns
    again = run(work, root / "images", root / "reconstruction", holdout=["01.jpg"],
                progress=False, conf=EVERY_POSE)
    assert (work / "matches-sift-nn.h5").stat().st_mtime_ns == stamp  # reused
    np.testing.assert_array_equal(read_poses(again.poses)["01.jpg"].rotation,
                                  poses["01.jpg"].rotation)  # seeded: identical
    # A given pair file replaces retrieval for that run only.
    given = tmp_path / "pairs.txt"
    given.write_text("01.jpg 03.jpg\n")
    run(work, root / "images", root / "reconstruction", holdout=["01.jpg"], pairs=given,
        progress=False, conf=EVERY_POSE)
    assert read_pairs(work / "pairs-query.txt") == {"01.jpg": ["03.jpg"]}
    run(work, root / "images", root / "reconstruction", holdout=["01.jpg"], progress=False,
        conf=EVERY_POSE)
    retrieved = read_pairs(work / "pairs-query.txt")["01.jpg"]
    assert sorted(retrieved) == ["00.jpg", "02.jpg", "03.jpg"]  # every db image, top-10

    # The across-scenes report opens with the comparison table and embeds its pictures.
    md = write_scenes_report({"maupertuis": work, "again": work}, tmp_path / "rep")
    text = md.read_text()
    lines = text.splitlines()
    first_table = next(i for i, line in enumerate(lines) if line.startswith("|"))
    first_section = next(i for i, line in enumerate(lines) if line.startswith("## "))
    assert first_table < first_section
    assert lines[first_table].startswith("| method | maupertuis | again |")
    pictures = re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)
    assert "error_curves_maupertuis.png" in pictures
    assert any(p.startswith("matches_maupertuis_01.jpg") for p in pictures)
    for name in pictures:
        img = mpimg.imread(tmp_path / "rep" / name)
        assert img.ndim == 3 and img.shape[0] > 100 and img.std() > 0.01
    curves = mpimg.imread(tmp_path / "rep" / "error_curves_maupertuis.png")
    assert curves.shape[:2] == (400, 1000)


@pytest.mark.slow
def test_demo_localizes_most_images(tmp_path):
    outputs = demo.main(tmp_path / "demo", progress=False)
    report = json.loads(outputs["sift-nn:json"].read_text())
    assert report["extra"]["n_localized"] >= 8
    assert report["extra"]["median_center_error_relative"] < 0.05
    assert len(read_poses(outputs["sift-nn:poses"])) == report["extra"]["n_localized"]


def _without_times(log: dict) -> dict:
    """A pose log without its seconds (the machine's, not the run's)."""
    return {**log, "queries": [{k: v for k, v in q.items() if k != "time_s"}
                               for q in log["queries"]]}


@pytest.mark.slow
def test_whole_run_on_a_cluster_writes_the_serial_runs_files(tmp_path):
    """`localize --workers 2`: the matches file, poses.txt and the pose log (seconds apart)
    are the serial run's, matched on the cluster and, with the matches reused, localized
    (DGC-GNN's identity on the cluster: tests/test_distributed.py)."""
    matcher = "sift-nn"
    pytest.importorskip("distributed")
    from typer.testing import CliRunner

    from dgcloc.cli import app

    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    args = ["localize", "--images", root / "images", "--sfm", root / "reconstruction",
            "--holdout", "01.jpg", "--holdout", "03.jpg", "--matcher", matcher, "--no-verify"]
    serial, cluster = tmp_path / "serial", tmp_path / "cluster"
    matches = f"matches-{matcher}.h5"
    runner = CliRunner()
    made = None
    for work, extra in ((serial, []), (cluster, ["--workers", "2"]), (cluster, ["--workers", "2"])):
        result = runner.invoke(app, [str(a) for a in [*args, "--workdir", work, *extra]])
        assert result.exit_code == 0, result.output
        assert (work / matches).read_bytes() == (serial / matches).read_bytes()
        assert (work / "poses.txt").read_bytes() == (serial / "poses.txt").read_bytes()
        assert _without_times(json.loads((work / "poses_log.json").read_text())) == \
            _without_times(json.loads((serial / "poses_log.json").read_text()))
        if work == cluster:  # the second cluster run localizes the matches it reuses
            made = made or (cluster / matches).stat().st_mtime_ns
            assert (cluster / matches).stat().st_mtime_ns == made
    report = json.loads((cluster / "report.json").read_text())
    assert {"cluster_start", "ship", "match + localize"} <= set(report["timings"])
