"""Bad input through the real command line: one line naming the file, exit 1, no output."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from builders import make_features, toy_map, write_features_file


def dgcloc(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "dgcloc.cli", *map(str, args)],
        capture_output=True, text=True, cwd=cwd, timeout=120,
    )


def assert_clean_error(proc, *fragments):
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error:") and "Traceback" not in proc.stderr
    for fragment in fragments:
        assert str(fragment) in lines[0], lines[0]


@pytest.fixture
def workdir(tmp_path, rng):
    """A small valid work directory: features of db images a, b, c and a toy map."""
    write_features_file(tmp_path / "features.h5", {n: make_features(rng, 20) for n in "abc"})
    toy_map().save(tmp_path / "map.h5")
    (tmp_path / "pairs-query.txt").write_text("q.jpg a\nq.jpg b\n")
    (tmp_path / "queries.txt").write_text("q.jpg SIMPLE_PINHOLE 100 100 50 50 50\n")
    return tmp_path


def test_help_lists_subcommands():
    proc = dgcloc("--help")
    assert proc.returncode == 0
    for cmd in ("extract", "map", "pairs", "match", "localize", "report", "demo"):
        assert cmd in proc.stdout


@pytest.mark.parametrize("case", ["missing", "unreadable", "no-keypoints"])
def test_extract_bad_image(tmp_path, case):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "ok.png"), (np.random.default_rng(0).random((64, 64)) * 255)
                .astype(np.uint8))
    if case == "unreadable":
        (images / "bad.png").write_bytes(b"not an image")
    elif case == "no-keypoints":
        cv2.imwrite(str(images / "bad.png"), np.zeros((40, 40), np.uint8))
    (tmp_path / "list.txt").write_text("ok.png\nbad.png\n")
    proc = dgcloc("extract", "--images", images, "--image-list", tmp_path / "list.txt",
                  "--workdir", tmp_path)
    msg = {"missing": "image not found", "unreadable": "cannot read image",
           "no-keypoints": "no keypoints"}[case]
    assert_clean_error(proc, images / "bad.png", msg)
    assert not (tmp_path / "features.h5").exists()


def test_map_model_without_points(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    pycolmap.Reconstruction().write(model)
    proc = dgcloc("map", "--sfm", model, "--workdir", tmp_path)
    assert_clean_error(proc, model, "no 3D points")
    assert not (tmp_path / "map.h5").exists()


def test_match_query_missing_from_features(workdir):
    proc = dgcloc("match", "--queries", workdir / "queries.txt", "--workdir", workdir)
    assert_clean_error(proc, workdir / "features.h5", "'q.jpg' is not in the features file")
    assert not (workdir / "matches-sift-nn.h5").exists()


@pytest.mark.parametrize(
    "which, text, msg",
    [
        ("pairs", "q.jpg a 0.9\n", "line 1"),
        ("queries", "q.jpg SIMPLE_PINHOLE 100 100 nan 50 50\n", "non-finite"),
        ("queries", "q.jpg SIMPLE_PINHOLE 100\n", "line 1"),
    ],
)
def test_match_malformed_inputs(workdir, which, text, msg):
    bad = workdir / f"bad_{which}.txt"
    bad.write_text(text)
    queries = bad if which == "queries" else workdir / "queries.txt"
    pairs = bad if which == "pairs" else workdir / "pairs-query.txt"
    proc = dgcloc("match", "--workdir", workdir, "--queries", queries, "--pairs", pairs)
    assert_clean_error(proc, bad, msg)
    assert not (workdir / "matches-sift-nn.h5").exists()


def test_report_malformed_pose_file(tmp_path):
    gt = tmp_path / "gt.txt"
    gt.write_text("q.jpg 1 0 0 0 0 0 0\n")
    bad = tmp_path / "poses.txt"
    bad.write_text("q.jpg 1 0 0 0 0 0\n")
    proc = dgcloc("report", "--poses", bad, "--gt", gt, "--output", tmp_path / "rep")
    assert_clean_error(proc, bad, "line 1")
    assert not (tmp_path / "rep" / "report.json").exists()


def test_missing_input_file(tmp_path):
    proc = dgcloc("map", "--info", tmp_path / "nope.h5")
    assert_clean_error(proc, tmp_path / "nope.h5", "file not found")


def test_data_triangulate_bad_inputs(tmp_path):
    assert_clean_error(dgcloc("data", "triangulate", "--scene", "stairs", "--root", tmp_path),
                       "scene folder", tmp_path)
    assert_clean_error(dgcloc("data", "triangulate", "--dataset", "cambridge", "--scene", "x",
                              "--root", tmp_path), "7scenes only")
    (tmp_path / "stairs").mkdir()
    assert_clean_error(dgcloc("data", "triangulate", "--scene", "stairs", "--root", tmp_path),
                       "split file not found")


def test_evaluate_matching_k_needs_grouped_samples(tmp_path):
    """--k 10 on a cache with one db image per query says how to build a grouped one."""
    import dgcloc as package

    assert_clean_error(dgcloc("evaluate-matching", "--samples", tmp_path / "none.h5",
                              "--output", tmp_path / "out"), "none.h5")
    cache = tmp_path / "syn.h5"
    textures = Path(package.__file__).parent / "data" / "sacre_coeur"
    proc = dgcloc("train-data", "synthetic", "--output", cache, "-n", 2, "--textures", textures)
    assert proc.returncode == 0, proc.stderr
    for k, fragment in ((10, "--db-per-query"), (0, "--k must be an integer ≥ 1")):
        assert_clean_error(dgcloc("evaluate-matching", "--samples", cache, "--output",
                                  tmp_path / "out", "--k", k), fragment)


def test_weights_export_bad_inputs(tmp_path):
    assert_clean_error(dgcloc("weights", "export", tmp_path / "none.ckpt", tmp_path / "w.pt"),
                       "none.ckpt", "not found")
    other = tmp_path / "other.ckpt"
    other.write_text("not a checkpoint")
    assert_clean_error(dgcloc("weights", "export", other, tmp_path / "w.pt"), "other.ckpt")
    assert not (tmp_path / "w.pt").exists()
