"""Bad input through the real command line, as a new user gives it (issue 12).

Every case runs ``dgcloc`` in-process (``CliRunner``: the same command group, exit codes and
stderr lines as the console entry point) next to a finished run on real photos (Maupertuis,
one held-out query), and asserts the exit code, one message line without a traceback, and
that none of the run's files changed. Stage files from other runs, maps of another scene,
bad numbers, bad query lists and bad names are all refused before anything is written.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import shared_path
from typer.testing import CliRunner

from dgcloc.cli import app
from dgcloc.io.atomic import atomic_path, remove_stale_temporaries
from dgcloc.io.colmap import holdout_queries
from dgcloc.io.text import read_poses, write_poses, write_query_list

QUERY = "01.jpg"


@dataclass
class Finished:
    """What a finished command left: its exit code and its two streams."""

    returncode: int
    stdout: str
    stderr: str


def dgcloc(*args) -> Finished:
    """One command line, in-process; an exception the group let through is a traceback on
    stderr, as the console would show it. Signals need a real process (Popen, below)."""
    result = CliRunner().invoke(app, [str(a) for a in args])
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        stderr += "Traceback\n" + "".join(traceback.format_exception(result.exception))
    return Finished(result.exit_code, result.stdout, stderr)


def message_lines(proc) -> list[str]:
    """stderr without rich's progress bars (which a terminal would redraw in place)."""
    return [ln for ln in proc.stderr.splitlines() if ln.strip() and "━" not in ln]


def digests(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@dataclass
class Run:
    """A finished whole run (``good``) and the files a user would have beside it."""

    root: Path
    images: Path
    model: Path
    good: Path
    queries: Path
    gt: Path
    other: Path  # stage files of other runs and scenes


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Run:
    data = shared_path("data", "real", "maupertuis_colmap_kapture")
    root = tmp_path_factory.mktemp("untrusted")
    images, model = data / "images", data / "reconstruction"
    good, other = root / "good", root / "other"
    other.mkdir()
    proc = dgcloc("localize", "--images", images, "--sfm", model, "--holdout", QUERY,
                  "--no-verify", "--workdir", good)  # 01.jpg's weak SIFT pose is kept
    assert proc.returncode == 0, proc.stderr
    cams, gt = holdout_queries(model, [QUERY])
    write_query_list(root / "queries.txt", cams)
    write_poses(root / "gt.txt", gt)
    # Features of another run: other settings.
    assert dgcloc("extract", "--images", images, "--output", other / "features-512.h5",
                  "--max-keypoints", 512).returncode == 0
    # Another scene: the same photos, another reconstruction (points moved by 1 unit).
    scene2 = other / "model2"
    scene2.mkdir()
    for name in ("cameras.txt", "images.txt"):
        shutil.copy(model / name, scene2 / name)
    lines = []
    for line in (model / "points3D.txt").read_text().splitlines():
        tokens = line.split()
        if line.startswith("#") or len(tokens) < 8:
            lines.append(line)
            continue
        tokens[1:4] = [repr(float(v) + 1.0) for v in tokens[1:4]]
        lines.append(" ".join(tokens))
    (scene2 / "points3D.txt").write_text("\n".join(lines) + "\n")
    proc = dgcloc("map", "--sfm", scene2, "--features", good / "features.h5", "--holdout",
                  QUERY, "--output", other / "map-scene2.h5")
    assert proc.returncode == 0, proc.stderr
    return Run(root, images, model, good, root / "queries.txt", root / "gt.txt", other)


def query_list(tmp: Path, line: str) -> Path:
    path = tmp / "queries.txt"
    path.write_text(line + "\n")
    return path


CAMERA = "SIMPLE_PINHOLE 1919 1079 1847.53 959.5 539.5"


def stage_localize(r: Run, **given) -> list:
    """``dgcloc localize --matches`` on the good run, with some files replaced."""
    args = {"--matches": r.good / "matches-sift-nn.h5", "--queries": r.queries,
            "--features": r.good / "features.h5", "--map": r.good / "map.h5",
            "--workdir": r.good, **given}
    return ["localize", *[v for kv in args.items() for v in kv], "--no-verify"]


def stage_match(r: Run, **given) -> list:
    args = {"--queries": r.queries, "--features": r.good / "features.h5",
            "--map": r.good / "map.h5", "--pairs": r.good / "pairs-query.txt",
            "--output": r.good / "matches-sift-nn.h5", **given}
    return ["match", *[v for kv in args.items() for v in kv]]


def edited(r: Run, tmp: Path, name: str, key: str, change: Callable) -> Path:
    """A copy of the good run's stage file ``name`` with dataset ``key`` replaced by
    ``change(its data)``."""
    import h5py

    path = tmp / name
    shutil.copy(r.good / name, path)
    with h5py.File(path, "r+") as fd:
        data = fd[key][()]
        del fd[key]
        fd[key] = change(data)
    return path


def model_with(r: Run, tmp: Path, name: str, change: Callable[[bytes], bytes],
               binary: bool = True) -> list:
    """``dgcloc map`` on a copy of the model (binary or text) with file ``name`` changed."""
    import pycolmap

    model = tmp / "model"
    if binary:
        model.mkdir()
        pycolmap.Reconstruction(str(r.model)).write_binary(str(model))
    else:
        shutil.copytree(r.model, model)
    (model / name).write_bytes(change((model / name).read_bytes()))
    return ["map", "--sfm", model, "--features", r.good / "features.h5", "--output",
            tmp / "m.h5"]


def fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def link(path: Path, target: Path) -> Path:
    path.symlink_to(target)
    return path


def whole(r: Run, *extra) -> list:
    return ["localize", "--images", r.images, "--sfm", r.model, "--holdout", QUERY,
            "--workdir", r.good, *extra]  # fails before any stage: verification is irrelevant


def truncated_jpeg(tmp: Path) -> list:
    folder = tmp / "images"
    folder.mkdir()
    image = cv2.imread(str(shared_path("data", "real", "maupertuis_colmap_kapture", "images",
                                       QUERY)))
    data = cv2.imencode(".jpg", image)[1].tobytes()
    (folder / "cut.jpg").write_bytes(data[: len(data) // 2])
    return ["extract", "--images", folder, "--output", tmp / "features.h5"]


def log_of_other_poses(r: Run, tmp: Path) -> list:
    poses = tmp / "poses.txt"
    poses.write_text((r.good / "poses.txt").read_text().replace(" 0.", " 0.1", 1))
    return ["report", "--poses", poses, "--gt", r.gt, "--log", r.good / "poses_log.json",
            "--output", tmp / "rep"]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def not_json(tmp: Path) -> Path:
    path = tmp / "log.json"
    path.write_text("poses: yes\n")
    return path


def gt_of(tmp: Path, names: list[str]) -> Path:
    path = tmp / "gt.txt"
    path.write_text("".join(f"{n} 1 0 0 0 0 0 0\n" for n in names))
    return path


# (id, command line from (run, scratch folder), exit code, fragments of the message line)
Case = tuple[str, Callable[[Run, Path], list], int, tuple[str, ...]]
CASES: list[Case] = [
    # --- stage files that belong to another run or scene
    ("features of another run (localize)",
     lambda r, t: stage_localize(r, **{"--features": r.other / "features-512.h5"}), 1,
     ("made from another features file", "features-512.h5")),
    ("features of another run (match)",
     lambda r, t: stage_match(r, **{"--features": r.other / "features-512.h5"}), 1,
     ("map.h5 was made from another features file",)),
    ("map of another scene", lambda r, t: stage_localize(r, **{"--map": r.other / "map-scene2.h5"}),
     1, ("matches-sift-nn.h5 was made from another map file", "map-scene2.h5")),
    ("features file as the map",
     lambda r, t: stage_localize(r, **{"--map": r.good / "features.h5"}), 1,
     ("not a dgcloc map file",)),
    ("extract into a file of other settings",
     lambda r, t: ["extract", "--images", r.images, "--output", r.good / "features.h5",
                   "--max-keypoints", 100], 1, ("other settings", "max_keypoints 1024 → 100",
                                                "--overwrite")),
    ("query camera other than at match time",
     lambda r, t: stage_localize(r, **{"--queries": query_list(
         t, f"{QUERY} SIMPLE_PINHOLE 1919 1079 1800 959.5 539.5")}), 1,
     ("matched with another camera",)),
    ("query camera with an absurd distortion (issue 29)",
     lambda r, t: stage_match(r, **{"--queries": query_list(
         t, f"{QUERY} SIMPLE_RADIAL 1919 1079 1847.53 959.5 539.5 1e30")}), 1,
     ("does not map the image's corners back", "line 1")),
    ("query camera with a principal point outside the image",
     lambda r, t: stage_match(r, **{"--queries": query_list(
         t, f"{QUERY} SIMPLE_PINHOLE 1919 1079 1847.53 5000 539.5")}), 1,
     ("principal point cx = 5000 lies outside", "line 1")),
    ("query camera with a focal length of 1e12",
     lambda r, t: stage_match(r, **{"--queries": query_list(
         t, f"{QUERY} SIMPLE_PINHOLE 1919 1079 1e12 959.5 539.5")}), 1,
     ("is implausible for a 1919x1079 image", "line 1")),
    ("query size other than the image",
     lambda r, t: stage_match(r, **{"--queries": query_list(
         t, f"{QUERY} SIMPLE_PINHOLE 1000 1079 1847.53 959.5 539.5")}), 1,
     ("1000x1079 camera", "1919x1079")),
    # --- numbers out of range: refused before any stage runs
    *[(f"localize {opt} {val}", lambda r, t, o=opt, v=val: whole(r, o, v), 1, (msg,))
      for opt, val, msg in [
          ("--topk", -1, "--topk must be an integer ≥ 1, got -1"),
          ("--topk", 0, "--topk must be an integer ≥ 1"),
          ("--iterations", 0, "--iterations must be an integer ≥ 1"),
          ("--confidence", 0, "--confidence must be in (0, 1)"),
          ("--confidence", 1.5, "--confidence must be in (0, 1), got 1.5"),
          ("--max-error-px", 0, "--max-error-px must be > 0"),
          ("--max-error-px", "nan", "--max-error-px must be > 0, got nan"),
          ("--seed", -1, "--seed must be an integer ≥ 0"),
          ("--solver", "ceres", "--solver must be one of opencv, pycolmap"),
      ]],
    ("localize --merge middle",
     lambda r, t: whole(r, "--matcher", "dgcgnn", "--merge", "middle"), 1,
     ("--merge must be 'after' or 'before'",)),
    ("localize --merge with sift-nn", lambda r, t: whole(r, "--merge", "before"), 1,
     ("--merge is an option of dgcgnn, not of sift-nn",)),
    ("localize --match-threshold 1.5",
     lambda r, t: whole(r, "--matcher", "dgcgnn", "--match-threshold", 1.5), 1,
     ("--match-threshold must be in [0, 1], got 1.5",)),
    ("localize --topk abc", lambda r, t: whole(r, "--topk", "abc"), 2,
     ("Invalid value for '--topk'", "dgcloc localize --help")),
    ("match --topk 0", lambda r, t: [*stage_match(r), "--topk", 0], 1, ("--topk must be",)),
    ("pairs --topk -1", lambda r, t: ["pairs", "--workdir", r.good, "--topk", -1], 1,
     ("--topk must be",)),
    ("extract --max-keypoints 0",
     lambda r, t: ["extract", "--images", r.images, "--output", t / "f.h5", "--max-keypoints",
                   0], 1, ("--max-keypoints must be an integer ≥ 1",)),
    ("map --max-align-px 0",
     lambda r, t: ["map", "--sfm", r.model, "--workdir", r.good, "--max-align-px", 0], 1,
     ("--max-align-px must be > 0",)),
    ("demo --topk 0", lambda r, t: ["demo", "--workdir", t, "--topk", 0], 1,
     ("--topk must be",)),
    ("evaluate-matching --k 0",
     lambda r, t: ["evaluate-matching", "--samples", t / "s.h5", "--output", t, "--k", 0], 1,
     ("--k must be",)),
    ("bench --runs 0", lambda r, t: ["bench", "--runs", 0], 1, ("--runs must be",)),
    ("train-data -n 0",
     lambda r, t: ["train-data", "synthetic", "--output", t / "s.h5", "-n", 0], 1,
     ("-n must be",)),
    ("train --max-steps 0",
     lambda r, t: ["train", "--config", t / "c.json", "--max-steps", 0], 1,
     ("--max-steps must be",)),
    ("train config with lr 0",
     lambda r, t: ["train", "--config", _write(t / "c.json", '{"lr": 0}')], 1,
     ("c.json", "lr must be > 0, got 0")),
    ("train config with npts high < low",
     lambda r, t: ["train", "--config", _write(t / "c.json", '{"npts": [500, 100]}')], 1,
     ("npts must be [low, high] with low ≤ high",)),
    ("train-data --seed -1",
     lambda r, t: ["train-data", "synthetic", "--output", t / "s.h5", "--seed", -1], 1,
     ("--seed must be an integer ≥ 0",)),
    ("report --threshold -1,2",
     lambda r, t: ["report", "--poses", r.good / "poses.txt", "--gt", r.gt, "--output", t,
                   "--threshold", "-1,2"], 1, ("--threshold must be 'T,R' with positive",)),
    ("benchmark of an unknown scene",
     lambda r, t: ["benchmark", "localization", "--scene", "atlantis", "--output", t / "b"], 1,
     ("unknown benchmark scene 'atlantis'",)),
    ("benchmark --folds 0",
     lambda r, t: ["benchmark", "localization", "--folds", 0, "--output", t / "b"], 1,
     ("--folds must be an integer in [1, 5]",)),
    ("localize --min-coverage 2", lambda r, t: whole(r, "--min-coverage", 2), 1,
     ("--min-coverage must be in [0, 1]",)),
    ("localize --no-verify --min-inliers 30",
     lambda r, t: whole(r, "--no-verify", "--min-inliers", 30), 1,
     ("cannot be given with --no-verify",)),
    ("report --pictures -1",
     lambda r, t: ["report", "--run", f"a={r.good}", "--output", t, "--pictures", -1], 1,
     ("--pictures must be",)),
    # --- query lists
    *[(f"query list: {what}", lambda r, t, ln=line: stage_match(r, **{"--queries":
                                                                 query_list(t, ln)}), 1, msgs)
      for what, line, msgs in [
          ("focal 0", f"{QUERY} SIMPLE_PINHOLE 1919 1079 0 959.5 539.5",
           ("line 1", "focal length f must be > 0, got 0")),
          ("negative focal", f"{QUERY} SIMPLE_PINHOLE 1919 1079 -1847.53 959.5 539.5",
           ("focal length f must be > 0",)),
          ("infinite parameter", f"{QUERY} SIMPLE_PINHOLE 1919 1079 1847.53 inf 539.5",
           ("line 1",)),
          ("width not a number", f"{QUERY} SIMPLE_PINHOLE wide 1079 1847.53 959.5 539.5",
           ("width 'wide' is not an integer",)),
          ("duplicate name", f"{QUERY} {CAMERA}\n{QUERY} {CAMERA}", ("already listed on line 1",)),
          ("absolute name", f"/etc/{QUERY} {CAMERA}", ("absolute path",)),
          ("name outside the image root", f"../{QUERY} {CAMERA}", ("outside the image folder",)),
      ]],
    ("image list with '..'",
     lambda r, t: ["extract", "--images", r.images, "--output", t / "f.h5", "--image-list",
                   query_list(t, "../../etc/passwd")], 1, ("outside the image folder",)),
    # --- other silent or traceback cases
    ("map --holdout leaving no points",
     lambda r, t: ["map", "--sfm", r.model, "--features", r.good / "features.h5",
                   "--output", r.good / "map.h5", "--holdout", "00.jpg", "--holdout",
                   "02.jpg", "--holdout", "03.jpg"], 1, ("no 3D points", "nothing was written")),
    ("truncated JPEG", lambda r, t: truncated_jpeg(t), 1, ("truncated",)),
    ("report --log not JSON",
     lambda r, t: ["report", "--poses", r.good / "poses.txt", "--gt", r.gt, "--log",
                   not_json(t), "--output", t / "rep"], 1, ("log.json", "JSON")),
    ("report --log of other poses", log_of_other_poses, 1, ("belongs to other poses",)),
    ("poses of other images than the ground truth",
     lambda r, t: ["report", "--poses", r.good / "poses.txt", "--gt",
                   gt_of(t, ["zz.jpg"]), "--output", t / "rep"], 1, ("same image names",)),
    ("--gt that misses a query",
     lambda r, t: ["localize", "--images", r.images, "--sfm", r.model, "--holdout", QUERY,
                   "--gt", gt_of(t, ["00.jpg"]), "--workdir", t / "w"], 1,
     ("no ground-truth pose", QUERY)),
    ("--holdout with --queries", lambda r, t: whole(r, "--queries", r.queries), 1,
     ("either --queries or --holdout",)),
    ("--dataset with --images",
     lambda r, t: ["localize", "--dataset", "7scenes", "--scene", "stairs", "--root", t,
                   "--images", r.images], 1, ("--images is not used in a benchmark scene",)),
    ("data check --route foo",
     lambda r, t: ["data", "check", "--dataset", "7scenes", "--root", t, "--route", "foo"], 1,
     ("no 'foo' route",)),
    ("--output in a whole run", lambda r, t: whole(r, "--output", t / "p.txt"), 1,
     ("--output is not used in a whole run",)),
    # --- outputs that would destroy another file: refused before any work
    ("match --output over its features",
     lambda r, t: stage_match(r, **{"--output": r.good / "features.h5"}), 1,
     ("is one of this command's inputs", "features.h5")),
    ("localize --output over the map",
     lambda r, t: ["localize", "--matches", r.good / "matches-sift-nn.h5", "--features",
                   r.good / "features.h5", "--map", r.good / "map.h5", "--output",
                   r.good / "map.h5"], 1, ("is one of this command's inputs", "map.h5")),
    ("adapt --output of a record's name",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", t / "w.json",
                   "--steps", 2], 1, ("cannot end in .json", "give a .pt path")),
    ("adapt --output a folder",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", t,
                   "--steps", 2], 1, ("the output is a folder",)),
    ("adapt --output ''",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", "",
                   "--steps", 2], 1, ("an output path is empty",)),
    ("adapt --minutes 1e308",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", t / "w.pt",
                   "--minutes", "1e308"], 1, ("--minutes must be in (0, 10080]",)),
    ("adapt --steps 10^23",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", t / "w.pt",
                   "--steps", 10**23], 1, ("--steps must be an integer in [1, 10000000]",)),
    ("adapt --freeze bogus (before the samples are built)",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", t / "w.pt",
                   "--steps", 2, "--freeze", "bogus"], 1, ("no module 'bogus'",)),
    ("adapt --loss bogus (before the samples are built)",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", t / "w.pt",
                   "--steps", 2, "--loss", "bogus"], 1, ("--loss must be one of",)),
    ("demo --weights missing", lambda r, t: ["demo", "--workdir", t / "d", "--weights",
                                             t / "none.pt"], 1, ("weights not found",)),
    ("extract --output a pipe", lambda r, t: ["extract", "--images", r.images, "--output",
                                              fifo(t / "f.h5")], 1,
     ("not a regular file", "f.h5")),
    ("adapt --output a device (/dev/null)",
     lambda r, t: ["adapt", "--images", r.images, "--sfm", r.model, "--output", "/dev/null",
                   "--steps", 2], 1, ("not a regular file", "/dev/null")),
    ("extract --output a link",
     lambda r, t: ["extract", "--images", r.images, "--output",
                   link(t / "l.h5", r.good / "features.h5")], 1, ("the output is a link",)),
    ("--adapt with sift-nn", lambda r, t: whole(r, "--adapt"), 1,
     ("adapt DGC-GNN; they cannot be given with --matcher sift-nn",)),
    ("--no-adapt with --adapt-minutes",
     lambda r, t: whole(r, "--matcher", "dgcgnn", "--no-adapt", "--adapt-minutes", 5), 1,
     ("cannot be given with --no-adapt",)),
    ("a whole run of another matcher in a run's workdir",
     lambda r, t: whole(r, "--matcher", "xfeat-nn"), 1,
     ("holds the whole run of sift-nn on sift keypoints", "needs another --workdir")),
    # --- corrupt or foreign stage files and models: one line naming the file (issue 29)
    ("features keypoints of shape (N, 3)",
     lambda r, t: stage_localize(r, **{"--features": edited(
         r, t, "features.h5", f"{QUERY}/keypoints", lambda a: np.c_[a, a[:, 0]])}), 1,
     ("corrupt features of '01.jpg'", "keypoints", "(N, 2)")),
    ("features keypoints of strings",
     lambda r, t: stage_localize(r, **{"--features": edited(
         r, t, "features.h5", f"{QUERY}/keypoints", lambda a: np.array([b"x"] * len(a)))}), 1,
     ("corrupt features of '01.jpg'", "keypoints")),
    ("map point indices out of range",
     lambda r, t: stage_localize(r, **{"--map": edited(
         r, t, "map.h5", "images/obs_point", lambda a: a + 10**6)}), 1,
     ("corrupt map file", "obs_point holds indices outside")),
    ("map with a NaN quaternion",
     lambda r, t: stage_localize(r, **{"--map": edited(
         r, t, "map.h5", "images/cam_from_world_qvec", lambda a: a * np.nan)}), 1,
     ("corrupt map file", "non-finite")),
    ("map xyz of shape (N, 2)",
     lambda r, t: stage_localize(r, **{"--map": edited(
         r, t, "map.h5", "points3D/xyz", lambda a: a[:, :2])}), 1,
     ("corrupt map file", "expected")),
    ("map observation offsets corrupted",
     lambda r, t: stage_localize(r, **{"--map": edited(
         r, t, "map.h5", "images/obs_offsets", lambda a: a[::-1].copy())}), 1,
     ("corrupt map file", "obs_offsets")),
    ("map image name leaving the image root",
     lambda r, t: stage_localize(r, **{"--map": edited(
         r, t, "map.h5", "images/names",
         lambda a: np.array([b"../../../../etc/passwd", *a[1:]], dtype=object))}), 1,
     ("points outside the image folder",)),
    ("matches of mismatched lengths",
     lambda r, t: stage_localize(r, **{"--matches": edited(
         r, t, "matches-sift-nn.h5", f"{QUERY}/scores", lambda a: a[:-3])}), 1,
     ("corrupt matches of '01.jpg'", "shapes")),
    ("matches with NaN scores",
     lambda r, t: stage_localize(r, **{"--matches": edited(
         r, t, "matches-sift-nn.h5", f"{QUERY}/scores", lambda a: a * np.nan)}), 1,
     ("corrupt matches of '01.jpg'", "non-finite")),
    ("cameras.bin 7 bytes short",
     lambda r, t: model_with(r, t, "cameras.bin", lambda b: b[:-7]), 1,
     ("truncated or not a COLMAP cameras.bin",)),
    ("truncated images.bin",
     lambda r, t: model_with(r, t, "images.bin", lambda b: b[:-100]), 1,
     ("truncated or not a COLMAP images.bin",)),
    ("truncated points3D.txt",
     lambda r, t: model_with(r, t, "points3D.txt", lambda b: b[:-200], binary=False), 1,
     ("cannot read COLMAP model",)),
    ("map --output without features",
     lambda r, t: ["map", "--sfm", r.model, "--output", t / "map.h5"], 1,
     ("give --features or --workdir",)),
]


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_in_one_line(run, tmp_path, case):
    _, build, code, fragments = case
    before = digests(run.good)
    args = build(run, tmp_path)
    inputs = digests(tmp_path)  # the bad inputs the case wrote; nothing may be added
    proc = dgcloc(*args)
    lines = message_lines(proc)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert "queries" not in lines[0] or "1 queries" not in lines[0]
    assert digests(run.good) == before, "a refused command changed the run's files"
    assert digests(tmp_path) == inputs, "a refused command wrote something"


# (id, command line, fragments of the single warning line); the command succeeds.
WARNINGS: list[tuple[str, Callable[[Run, Path], list], tuple[str, ...]]] = [
    ("duplicate pair lines",
     lambda r, t: stage_match(r, **{"--pairs": _pairs(t, ["02.jpg", "02.jpg", "03.jpg"]),
                                    "--output": t / "m.h5"}), ("repeated", "pairs.txt")),
    ("pairs naming images outside the map",
     lambda r, t: stage_match(r, **{"--pairs": _pairs(t, ["02.jpg", "zz.jpg"]),
                                    "--output": t / "m.h5"}), ("does not hold", "zz.jpg")),
    ("poses partly outside the ground truth",
     lambda r, t: ["report", "--poses", _poses_plus(r, t), "--gt", r.gt, "--output", t / "r"],
     ("same image names",)),
]


def _pairs(tmp: Path, dbs: list[str]) -> Path:
    path = tmp / "pairs.txt"
    path.write_text("".join(f"{QUERY} {d}\n" for d in dbs))
    return path


def _poses_plus(r: Run, tmp: Path) -> Path:
    path = tmp / "poses.txt"
    line = (r.good / "poses.txt").read_text()
    path.write_text(line + line.replace(QUERY, "zz.jpg"))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("case", WARNINGS, ids=[c[0] for c in WARNINGS])
def test_suspicious_input_is_warned_about(run, tmp_path, case):
    _, build, fragments = case
    before = digests(run.good)
    proc = dgcloc(*build(run, tmp_path))
    assert proc.returncode == 0, proc.stderr
    warnings = [ln for ln in message_lines(proc) if ln.startswith("warning:")]
    assert len(warnings) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in warnings[0], warnings[0]
    assert digests(run.good) == before


@pytest.mark.slow
def test_duplicate_pairs_do_not_fill_the_topk(run, tmp_path):
    from dgcloc.io.matches import read_all_matches

    pairs = _pairs(tmp_path, ["02.jpg", "02.jpg", "02.jpg", "03.jpg"])
    proc = dgcloc(*stage_match(run, **{"--pairs": pairs, "--output": tmp_path / "m.h5"}),
                  "--topk", 2)
    assert proc.returncode == 0, proc.stderr
    assert read_all_matches(tmp_path / "m.h5")[QUERY].db_images == ["02.jpg", "03.jpg"]


@pytest.mark.slow
def test_holdout_rerun_after_full_map_does_not_leak(run, tmp_path):
    """`dgcloc map` (full) then a whole run with --holdout in the same folder: the query's
    own points must not localize it; the rerun gives the fresh folder's pose."""
    work = tmp_path / "reused"
    assert dgcloc("extract", "--images", run.images, "--workdir", work).returncode == 0
    assert dgcloc("map", "--sfm", run.model, "--workdir", work).returncode == 0
    proc = dgcloc("localize", "--images", run.images, "--sfm", run.model, "--holdout", QUERY,
                  "--topk", 5, "--no-verify", "--workdir", work)
    assert proc.returncode == 0, proc.stderr
    fresh = tmp_path / "fresh"
    assert dgcloc("localize", "--images", run.images, "--sfm", run.model, "--holdout", QUERY,
                  "--topk", 5, "--no-verify", "--workdir", fresh).returncode == 0
    reused, new = read_poses(work / "poses.txt")[QUERY], read_poses(fresh / "poses.txt")[QUERY]
    np.testing.assert_allclose(reused.translation, new.translation, atol=1e-9)
    np.testing.assert_allclose(reused.rotation, new.rotation, atol=1e-9)
    # The map that holds the query's own points is gone: the rebuilt one lacks its image.
    from dgcloc.scene_map import SceneMap

    assert QUERY not in SceneMap.load(work / "map.h5").image_names


@pytest.mark.slow
def test_stage_mode_names_outputs_after_the_matcher(run, tmp_path):
    work = tmp_path / "w"
    shutil.copytree(run.good, work)
    shutil.copy(work / "matches-sift-nn.h5", work / "matches-other.h5")
    for matches in ("matches-sift-nn.h5", "matches-other.h5"):
        proc = dgcloc("localize", "--matches", work / matches, "--queries", run.queries,
                      "--gt", run.gt, "--no-verify", "--workdir", work)
        assert proc.returncode == 0, proc.stderr
        assert "1 queries" not in proc.stdout
    for tag in ("sift-nn", "other"):
        assert (work / f"poses-{tag}.txt").exists() and (work / f"poses-{tag}_log.json").exists()
        assert (work / f"report-{tag}" / "report.json").exists()
    proc = dgcloc("localize", "--matches", work / "matches-other.h5", "--queries", run.queries,
                  "--no-verify", "--workdir", work, "--output", tmp_path / "mine.txt")
    assert proc.returncode == 0 and (tmp_path / "mine_log.json").exists()
    proc = dgcloc("report", "--poses", work / "poses-other.txt", "--gt", run.gt, "--log",
                  work / "poses-other_log.json", "--output", tmp_path / "rep")
    assert proc.returncode == 0, proc.stderr


def _interrupt_when(argv: list[str], ready: Callable[[], bool]) -> tuple[int, str]:
    """Run ``dgcloc argv``, send Ctrl-C once ``ready()`` holds: (exit code, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "dgcloc.cli", *map(str, argv)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not ready() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


@pytest.mark.slow
def test_ctrl_c_prints_one_line(tmp_path):
    """Ctrl-C in the middle of a stage (its temporary output exists) and of an adaptation (its
    training samples are built): one line, exit 130, and no output file (writes are atomic)."""
    from dgcloc.demo import DEMO_IMAGES as images

    data = shared_path("data", "real", "maupertuis_colmap_kapture")
    runs = [
        (["extract", "--images", images, "--output", tmp_path / "features.h5"],
         lambda: bool(list(tmp_path.glob(".features.h5.*.tmp"))), tmp_path / "features.h5"),
        (["adapt", "--images", data / "images", "--sfm", data / "reconstruction", "--output",
          tmp_path / "w.pt", "--steps", 500, "--threads", 1],
         lambda: bool(list(tmp_path.glob("w_adapt/samples-*.h5"))), tmp_path / "w.pt"),
    ]
    for argv, ready, output in runs:
        code, err = _interrupt_when(argv, ready)
        assert code == 130, (argv[0], err)
        lines = message_lines(subprocess.CompletedProcess([], 130, "", err))
        assert len(lines) == 1 and lines[0].startswith("interrupted"), err
        assert not output.exists(), argv[0]


@pytest.mark.slow
def test_sigkill_leftovers_are_cleaned_by_the_next_run(tmp_path):
    """A stage killed with SIGKILL leaves its temporary file; the next write removes it."""
    from dgcloc.demo import DEMO_IMAGES as images

    output = tmp_path / "features.h5"
    proc = subprocess.Popen([sys.executable, "-m", "dgcloc.cli", "extract", "--images",
                             str(images), "--output", str(output)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".features.h5.*.tmp")) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(tmp_path.glob(".features.h5.*.tmp")) and not output.exists()
    rerun = dgcloc("extract", "--images", images, "--output", output)
    assert rerun.returncode == 0, rerun.stderr
    assert output.exists() and not list(tmp_path.glob(".features.h5.*.tmp"))


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    """SIGKILL leaves ``.<name>.<pid>.*.tmp``; the next write of the output removes it."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    stale = tmp_path / f".map.h5.{child.pid}.abcdef.tmp"
    stale.write_bytes(b"half a file")
    alive = tmp_path / f".map.h5.{os.getppid()}.abcdef.tmp"  # a live process's: kept
    alive.write_bytes(b"in progress")
    with atomic_path(tmp_path / "map.h5") as tmp:
        tmp.write_bytes(b"done")
    assert not stale.exists() and alive.exists()
    assert (tmp_path / "map.h5").read_bytes() == b"done"
    assert remove_stale_temporaries(tmp_path / "map.h5") == []


def test_dataset_protocol_keeps_the_given_pnp_options():
    """With --dataset the protocol preset is the base and every given option overrides it."""
    from dgcloc.pnp import configure as _pnp
    from dgcloc.pnp import confs

    conf = _pnp("dgcgnn", {"iterations": 500, "seed": 3, "solver": None, "max_error_px": None})
    assert (conf.iterations, conf.seed) == (500, 3)
    assert conf.max_error_normalized == confs["dgcgnn"].max_error_normalized
    conf = _pnp("dgcgnn", {"max_error_px": 8.0})
    assert conf.max_error_px == 8.0 and conf.max_error_normalized is None


@pytest.mark.slow
def test_benchmark_notes_reach_the_report(run, tmp_path):
    """A dataset scene's protocol caveats are written into report.json and report.md."""
    from dgcloc.datasets import BENCHMARK_PROTOCOLS, benchmark_scene
    from dgcloc.pipeline import RunConfig, run_scene

    cams, gt = holdout_queries(run.model, [QUERY])
    protocol = BENCHMARK_PROTOCOLS[("7scenes", "sfm")]
    scene = benchmark_scene(
        "7scenes", "maupertuis", "sfm", run.images, cams, gt, ["00.jpg", "02.jpg", "03.jpg"],
        None, sfm=run.model, notes=["model triangulated by dgcloc, not comparable to hloc"])
    run_scene(scene, tmp_path / "w", RunConfig(), progress=False)
    report = json.loads((tmp_path / "w" / "report.json").read_text())
    assert "model triangulated by dgcloc, not comparable to hloc" in report["notes"]
    assert protocol.notes in report["notes"]
    assert "model triangulated by dgcloc" in (tmp_path / "w" / "report.md").read_text()


MEMORY_CAP = 2 << 30  # bytes of address space for the capped runs (issue 29: 2 GB)


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    import zlib

    return (len(body).to_bytes(4, "big") + kind + body
            + zlib.crc32(kind + body).to_bytes(4, "big"))


def zero_png(path: Path, width: int, height: int) -> Path:
    """A valid all-black greyscale PNG, compressed row by row so that making it never holds
    the image (20000 x 20000 is about 0.4 MB on disk and 400 MB decoded)."""
    import zlib

    packer, row, parts = zlib.compressobj(9), b"\0" * (width + 1), []
    for _ in range(height):
        parts.append(packer.compress(row))
    parts.append(packer.flush())
    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header)
                     + _png_chunk(b"IDAT", b"".join(parts)) + _png_chunk(b"IEND", b""))
    return path


def png_claiming(path: Path, width: int, height: int) -> Path:
    """``path``'s PNG with an IHDR (CRC made right) that claims ``width`` x ``height``."""
    data = path.read_bytes()
    body = width.to_bytes(4, "big") + height.to_bytes(4, "big") + data[24:29]
    path.write_bytes(data[:8] + _png_chunk(b"IHDR", body) + data[33:])
    return path


def jpeg_claiming(path: Path, width: int, height: int) -> Path:
    """A real JPEG whose frame header (SOF0) claims ``width`` x ``height``."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
    sof = data.find(b"\xff\xc0")
    data[sof + 5: sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    path.write_bytes(bytes(data))
    return path


def crafted_points3d(r: Run, tmp: Path) -> Path:
    """A binary model whose points3D.bin has bytes 8-72 set to 0xFF: the first point's track
    claims about 2^64 entries."""
    import pycolmap

    model = tmp / "model"
    model.mkdir()
    pycolmap.Reconstruction(str(r.model)).write_binary(str(model))
    data = bytearray((model / "points3D.bin").read_bytes())
    data[8:72] = b"\xff" * 64
    (model / "points3D.bin").write_bytes(bytes(data))
    return model


def _one_image(tmp: Path, make: Callable[[Path], Path]) -> Path:
    folder = tmp / "images"
    folder.mkdir()
    make(folder)
    return folder


# (id, command line, fragments of the error line): each run under MEMORY_CAP.
BOUNDED = [
    ("a 20000 x 20000 all-zero PNG",
     lambda r, t: ["extract", "--images", _one_image(t, lambda f: zero_png(f / "z.png", 20000,
                                                                          20000)),
                   "--output", t / "f.h5"], ("400 megapixels", "z.png")),
    ("a PNG 60000 px wide",
     lambda r, t: ["extract", "--images", _one_image(t, lambda f: zero_png(f / "w.png", 60000,
                                                                          1)),
                   "--output", t / "f.h5"], ("sides up to 32766 px", "w.png")),
    ("a PNG header of 60000 x 60000",
     lambda r, t: ["extract", "--images", _one_image(t, lambda f: png_claiming(
         zero_png(f / "h.png", 16, 16), 60000, 60000)), "--output", t / "f.h5"],
     ("3600 megapixels", "h.png")),
    ("a JPEG header of 65000 x 65000",
     lambda r, t: ["extract", "--images", _one_image(t, lambda f: jpeg_claiming(
         f / "j.jpg", 65000, 65000)), "--output", t / "f.h5"], ("megapixels", "j.jpg")),
    ("points3D.bin with bytes 8-72 set to 0xFF",
     lambda r, t: ["map", "--sfm", crafted_points3d(r, t), "--features", r.good / "features.h5",
                   "--output", t / "m.h5"], ("points3D.bin",)),
]


@pytest.mark.slow
@pytest.mark.parametrize("case", BOUNDED, ids=[c[0] for c in BOUNDED])
def test_crafted_inputs_are_refused_under_a_memory_cap(run, tmp_path, case):
    """Small files that declare huge content are refused from their headers and record counts,
    in one line, by a process whose address space is capped at 2 GB."""
    _, build, fragments = case
    before = digests(run.good)
    args = [str(a) for a in build(run, tmp_path)]
    script = ("import resource, sys\n"
              f"resource.setrlimit(resource.RLIMIT_AS, ({MEMORY_CAP}, {MEMORY_CAP}))\n"
              "from dgcloc.cli import main\n"
              "sys.argv = ['dgcloc', *sys.argv[1:]]\n"
              "main()\n")
    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines = message_lines(proc)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "MemoryError" not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert not (tmp_path / "f.h5").exists() and not (tmp_path / "m.h5").exists()
    assert digests(run.good) == before, "a refused command changed the run's files"
