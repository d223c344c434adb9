"""The command line in-process (``CliRunner``): bad input is one line naming the file, exit 1,
no output; each stage finds its inputs from a work directory or a benchmark scene's name.
Subprocesses only where the process is the point: the entry point, and what it imports."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from builders import make_features, toy_map, write_features_file
from conftest import shared_path
from typer.testing import CliRunner

from dgcloc.cli import app
from dgcloc.io.text import read_poses

STAIRS = ("data", "real", "7scenes_stairs_kapture")
MAUPERTUIS = ("data", "real", "maupertuis_colmap_kapture")


def dgcloc(*args, env=None):
    return CliRunner().invoke(app, [str(a) for a in args], env=env)


def error_line(result) -> str:
    """The one ``error:`` line of a refused command (exit 1, no traceback)."""
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    lines = [ln for ln in result.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:") and "Traceback" not in result.output
    return lines[0]


def assert_clean_error(result, *fragments):
    line = error_line(result)
    for fragment in fragments:
        assert str(fragment) in line, line


@pytest.fixture
def workdir(tmp_path, rng):
    """A small valid work directory: features of db images a, b, c and a toy map."""
    write_features_file(tmp_path / "features.h5", {n: make_features(rng, 20) for n in "abc"})
    toy_map().save(tmp_path / "map.h5")
    (tmp_path / "pairs-query.txt").write_text("q.jpg a\nq.jpg b\n")
    (tmp_path / "queries.txt").write_text("q.jpg SIMPLE_PINHOLE 100 100 50 50 50\n")
    return tmp_path


def test_help_lists_subcommands():
    result = dgcloc("--help")
    assert result.exit_code == 0
    for cmd in ("extract", "map", "pairs", "match", "localize", "report", "demo"):
        assert cmd in result.stdout


def test_usage_error_names_the_help_to_read():
    result = dgcloc("localize", "--topk", "abc")
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1
    assert "Invalid value for '--topk'" in lines[0] and "`dgcloc localize --help`" in lines[0]
    assert "`dgcloc data --help`" in dgcloc("data", "foo").stderr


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
    result = dgcloc("extract", "--images", images, "--image-list", tmp_path / "list.txt",
                    "--workdir", tmp_path)
    msg = {"missing": "image not found", "unreadable": "cannot read image",
           "no-keypoints": "no keypoints"}[case]
    assert_clean_error(result, images / "bad.png", msg)
    assert not (tmp_path / "features.h5").exists()


def test_map_model_without_points(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    pycolmap.Reconstruction().write(model)
    result = dgcloc("map", "--sfm", model, "--workdir", tmp_path)
    assert_clean_error(result, model, "no 3D points")
    assert not (tmp_path / "map.h5").exists()


def test_match_query_missing_from_features(workdir):
    result = dgcloc("match", "--queries", workdir / "queries.txt", "--workdir", workdir)
    assert_clean_error(result, workdir / "features.h5", "'q.jpg' is not in the features file")
    assert not (workdir / "matches-sift-nn.h5").exists()


def test_matcher_options_belong_to_their_matcher(workdir):
    result = dgcloc("match", "--workdir", workdir, "--max-db-images", 5)
    assert_clean_error(result, "--max-db-images is an option of dgcgnn and lighterglue, "
                               "not of sift-nn")
    result = dgcloc("match", "--workdir", workdir, "--matcher", "lighterglue",
                    "--max-query-keypoints", 0)
    assert_clean_error(result, "--max-query-keypoints must be an integer ≥ 1")
    result = dgcloc("match", "--workdir", workdir, "--matcher", "lighterglue", "--bf16")
    assert_clean_error(result, "--bf16 is an option of dgcgnn, not of lighterglue")
    result = dgcloc("match", "--workdir", workdir, "--matcher-option", "mutual=maybe")
    assert_clean_error(result, "--matcher-option mutual: 'maybe' is not a bool")
    result = dgcloc("match", "--workdir", workdir, "--matcher-option", "seed=3")
    assert_clean_error(result, "KEY one of mutual, ratio_threshold for sift-nn")
    assert not list(workdir.glob("matches-*.h5"))


def test_matcher_option_reaches_the_matcher(workdir):
    """--matcher-option KEY=VALUE is the config field, typed: the matches file records it."""
    from dgcloc.provenance import read_h5_file

    (workdir / "pairs-query.txt").write_text("a b\na c\n")
    (workdir / "queries.txt").write_text("a SIMPLE_PINHOLE 120 90 50 60 45\n")
    result = dgcloc("match", "--workdir", workdir, "--matcher-option", "ratio_threshold=0.7",
                    "--matcher-option", "mutual=false")
    assert result.exit_code == 0, result.output
    described = read_h5_file(workdir / "matches-sift-nn.h5", "match").settings["matcher"]
    assert described["ratio_threshold"] == 0.7 and described["mutual"] is False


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
    result = dgcloc("match", "--workdir", workdir, "--queries", queries, "--pairs", pairs)
    assert_clean_error(result, bad, msg)
    assert not (workdir / "matches-sift-nn.h5").exists()


def test_report_malformed_pose_file(tmp_path):
    gt = tmp_path / "gt.txt"
    gt.write_text("q.jpg 1 0 0 0 0 0 0\n")
    bad = tmp_path / "poses.txt"
    bad.write_text("q.jpg 1 0 0 0 0 0\n")
    result = dgcloc("report", "--poses", bad, "--gt", gt, "--output", tmp_path / "rep")
    assert_clean_error(result, bad, "line 1")
    assert not (tmp_path / "rep" / "report.json").exists()


def test_missing_input_file(tmp_path):
    assert_clean_error(dgcloc("map", "--info", tmp_path / "nope.h5"), tmp_path / "nope.h5",
                       "file not found")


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
    result = dgcloc("train-data", "synthetic", "--output", cache, "-n", 2, "--textures", textures)
    assert result.exit_code == 0, result.output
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


# -- defaults: a work directory's files, a benchmark scene's name -------------------------


def test_stages_run_from_the_workdir_alone(tmp_path):
    """extract → map --holdout → pairs → match → localize → report, each given only what it
    cannot find in the work directory; the results are those of the explicit commands."""
    data = shared_path(*MAUPERTUIS)
    work = tmp_path / "w"
    assert_clean_error(dgcloc("extract", "--workdir", work), "give --images DIR")
    for args in (["extract", "--images", data / "images"],
                 ["map", "--sfm", data / "reconstruction", "--holdout", "01.jpg"],
                 ["pairs", "--queries", work / "queries.txt"]):
        result = dgcloc(*args, "--workdir", work)
        assert result.exit_code == 0, result.output
    assert dgcloc("extract", "--workdir", work).exit_code == 0  # its own image folder again
    assert_clean_error(dgcloc("match", "--workdir", tmp_path), "give --queries",
                       "has no queries.txt")
    for args in (["match", "--topk", 2], ["localize", "--no-verify"], ["report"]):
        result = dgcloc(*args, "--workdir", work)
        assert result.exit_code == 0, result.output
    assert (work / "matches-sift-nn.h5").exists()
    assert list(read_poses(work / "poses-sift-nn.txt")) == ["01.jpg"]
    report = json.loads((work / "report-sift-nn" / "report.json").read_text())
    assert report["hloc"]["n_queries"] == 1 and "localize" in report["timings"]
    explicit = dgcloc("localize", "--matches", work / "matches-sift-nn.h5", "--queries",
                      work / "queries.txt", "--no-verify", "--workdir", work, "--output",
                      tmp_path / "explicit.txt")
    assert explicit.exit_code == 0, explicit.output
    assert (tmp_path / "explicit.txt").read_text() == (work / "poses-sift-nn.txt").read_text()
    (work / "gt_poses.txt").unlink()
    assert_clean_error(dgcloc("report", "--workdir", work), "give --gt", "gt_poses.txt")


@pytest.fixture
def data_root(tmp_path, monkeypatch):
    """``$DGCLOC_DATA`` holding ``7scenes/stairs`` (the shared sample, no SfM model), with
    the current folder a fresh one."""
    root = tmp_path / "data"
    shutil.copytree(shared_path(*STAIRS), root / "7scenes" / "stairs")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DGCLOC_DATA", str(root))
    return root


def test_a_scene_name_is_enough_or_says_what_is_missing(data_root):
    """`dgcloc localize --scene stairs` finds the dataset and its root; the SfM route's
    missing model is listed as `dgcloc data check` lists it, with where to get it."""
    result = dgcloc("localize", "--scene", "stairs")
    line = error_line(result)
    assert "file(s) needed by the sfm route are missing under" in line, line
    assert str(data_root / "7scenes") in line
    assert "SfM model" in result.stdout and "dgcloc data triangulate" in result.stdout
    assert not Path("outputs").exists() or not any(Path("outputs").rglob("poses.txt"))
    assert_clean_error(dgcloc("localize", "--scene", "atlantis"), "unknown scene 'atlantis'",
                       "7scenes: chess", "cambridge: ")
    assert_clean_error(dgcloc("localize", "--scene", "all"), "--scene all needs --dataset")
    assert_clean_error(dgcloc("localize", "--scene", "KingsCollege"), "dataset root not found",
                       data_root / "cambridge", "DGCLOC_DATA")


def run_commands_in_one_process(argvs: list[list[str]], after_each: str = "",
                                after_all: str = "", timeout: int = 120):
    """``dgcloc ARGV`` for each of ``argvs`` through the console entry point, in one fresh
    process (what each imported stays in ``sys.modules``); each must exit 0. ``after_each`` /
    ``after_all`` are Python lines checked after each command / after the last."""
    script = (
        "import sys\n"
        "from dgcloc.cli import main\n"
        f"for argv in {argvs!r}:\n"
        "    sys.argv = ['dgcloc', *argv]\n"
        "    try:\n"
        "        main()\n"
        "    except SystemExit as stop:\n"
        "        assert stop.code in (0, None), f'{argv}: exit {stop.code}'\n"
        + "".join(f"    {line}\n" for line in after_each.splitlines())
        + "".join(f"{line}\n" for line in after_all.splitlines()))
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=timeout)


def test_whole_scene_run_imports_no_torch_and_writes_to_the_default_folder(data_root):
    """Through the console entry point: `dgcloc --help`, `dgcloc data triangulate --scene
    stairs` (the SfM model the shared sample lacks), then `dgcloc localize --scene stairs`
    (7Scenes found from the scene name, data from $DGCLOC_DATA, outputs in
    outputs/7scenes/stairs of the current folder) with sift-nn, never importing torch."""
    proc = run_commands_in_one_process(
        [["--help"], ["data", "triangulate", "--scene", "stairs"],
         ["localize", "--scene", "stairs", "--matcher", "sift-nn"]],
        after_each="assert 'torch' not in sys.modules, f'{argv}: torch imported'", timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = Path("outputs/7scenes/stairs")
    for name in ("features.h5", "map.h5", "matches-sift-nn.h5", "poses_log.json", "report.json"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["hloc"]["n_queries"] > 0
    assert f"→ {out / 'poses.txt'}" in proc.stdout
    # The sample's map holds ~20 points a fold: SIFT's poses have 4-5 inliers and a rival as
    # strong, every one metres off. The shared verification floor refuses them.
    for query in report["queries"]:
        assert not query["localized"] or (query["center_error"] < 0.5
                                          and query["rotation_deg"] < 10), query


def test_help_imports_only_what_it_parses():
    """`dgcloc --help` and a command's help load the CLI and nothing it does not print: no
    numpy, scipy, pycolmap, h5py or torch (docs/performance.md times it)."""
    proc = run_commands_in_one_process(
        [["--help"], ["localize", "--help"], ["adapt", "--help"]],
        after_all="heavy = {'numpy', 'scipy', 'pycolmap', 'h5py', 'torch', 'cv2'} & "
                  "set(sys.modules)\nassert not heavy, f'imported for help: {sorted(heavy)}'",
        timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_help_names_values_as_users_type_them():
    """No Python type names (<bool>, <list[str]>) in any command's help, and `localize --help`
    groups its options by mode."""
    import typer

    group = typer.main.get_command(app)
    commands = [[name] for name in group.commands]
    commands += [[name, sub] for name, cmd in group.commands.items()
                 for sub in getattr(cmd, "commands", {})]
    for words in [[], *commands]:
        result = dgcloc(*words, "--help")
        assert result.exit_code == 0, (words, result.output)
        assert "<bool>" not in result.output and "<list[" not in result.output, words
    text = dgcloc("localize", "--help").output
    for panel in ("Whole run on your scene", "Benchmark scene", "Stage mode", "Matching", "PnP",
                  "Verification"):
        assert panel in text, panel


def test_entry_point_errors_are_one_line_with_exit_codes():
    """The installed `dgcloc` script and `python -m dgcloc.cli`: one error line, exit 1 for
    a user error, 2 for a usage error."""
    script = Path(sys.executable).parent / "dgcloc"
    for command in ([str(script)], [sys.executable, "-m", "dgcloc.cli"]):
        proc = subprocess.run([*command, "map", "--info", "/nonexistent/map.h5"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 1 and proc.stderr.count("\n") == 1, proc.stderr
        assert proc.stderr.startswith("error: /nonexistent/map.h5")
    proc = subprocess.run([str(script), "localize", "--topk", "abc"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr


def test_stage_mode_verifies_with_the_rule_its_matches_file_records(tmp_path):
    """`localize --workdir W` on DGC-GNN's matches verifies with DGC-GNN's rule, not with the
    rule of `--matcher`'s default (sift-nn); an option stage mode does not use is refused."""
    from dataclasses import asdict

    from dgcloc.verification import default_for

    data = shared_path(*MAUPERTUIS)
    work = tmp_path / "w"
    for args in (["extract", "--images", data / "images"],
                 ["map", "--sfm", data / "reconstruction", "--holdout", "01.jpg"],
                 ["pairs", "--queries", work / "queries.txt"],
                 ["match", "--matcher", "dgcgnn", "--topk", 2]):
        result = dgcloc(*args, "--workdir", work)
        assert result.exit_code == 0, result.output
    matches = work / "matches-dgcgnn.h5"
    for unused in (["--topk", 3], ["--route", "depth"], ["--matcher", "sift-nn"],
                   ["--weights", matches]):
        assert_clean_error(dgcloc("localize", "--workdir", work, *unused),
                           f"{unused[0]} is not used in stage mode")
    assert not list(work.glob("poses-*"))
    result = dgcloc("localize", "--workdir", work)
    assert result.exit_code == 0, result.output
    log = json.loads((work / "poses-dgcgnn_log.json").read_text())
    assert log["verify"] == asdict(default_for("dgcgnn", detector="sift"))
    assert log["verify"] != asdict(default_for("sift-nn"))
    given = dgcloc("localize", "--workdir", work, "--min-inliers", 7, "--output",
                   tmp_path / "given.txt")
    assert given.exit_code == 0, given.output
    log = json.loads((tmp_path / "given_log.json").read_text())
    assert log["verify"]["min_inliers"] == 7
    assert log["verify"]["max_rival_ratio"] == default_for("dgcgnn").max_rival_ratio
    assert "confidence" in log["queries"][0]


def test_version_and_the_extras_name_in_help():
    """`dgcloc --version` prints the installed version; the help names the extra to install
    (its brackets were taken for markup: "needs pip install 'dgcloc'")."""
    from importlib.metadata import version

    result = dgcloc("--version")
    assert result.exit_code == 0 and result.stdout.strip() == f"dgcloc {version('dgcloc')}"
    help_text = " ".join(dgcloc("extract", "--help").stdout.split())
    assert "'dgcloc[learned]'" in help_text.replace("│ ", "").replace(" │", "")
