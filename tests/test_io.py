import h5py
import numpy as np
import pytest
from builders import make_features

from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera, Rigid3d
from dgcloc.io.features import (
    list_h5_names,
    open_h5,
    read_features,
    write_features,
)
from dgcloc.io.matches import QueryMatches, read_all_matches, write_query_matches
from dgcloc.io.text import (
    check_image_name,
    read_image_list,
    read_pairs,
    read_poses,
    read_query_list,
    write_pairs,
    write_poses,
    write_query_list,
)


def test_features_round_trip_hloc_layout(tmp_path, rng):
    path = tmp_path / "features.h5"
    a, b = make_features(rng), make_features(rng, 7, descriptors=False)
    with open_h5(path, "w") as fd:
        write_features(fd, "seq-01/frame-000000.color.png", a)
        write_features(fd, "img.jpg", b)
    assert list_h5_names(path) == ["img.jpg", "seq-01/frame-000000.color.png"]
    with h5py.File(path) as fd:  # hloc layout: nested groups, descriptors D x N
        grp = fd["seq-01"]["frame-000000.color.png"]
        assert grp["descriptors"].shape == (128, 50)
        assert grp["keypoints"].shape == (50, 2) and grp["colors"].dtype == np.uint8
        assert list(grp["image_size"][()]) == [120, 90]
    back = read_features(path, "seq-01/frame-000000.color.png")
    np.testing.assert_array_equal(back.keypoints, a.keypoints)
    np.testing.assert_array_equal(back.colors, a.colors)
    np.testing.assert_array_equal(back.descriptors, a.descriptors)
    assert read_features(path, "img.jpg").descriptors is None


def test_features_missing_image_is_a_clear_error(tmp_path, rng):
    path = tmp_path / "features.h5"
    with open_h5(path, "w") as fd:
        write_features(fd, "a.jpg", make_features(rng))
    with pytest.raises(DgclocError, match="'b.jpg' is not in the features file"):
        read_features(path, "b.jpg")
    with pytest.raises(DgclocError, match="file not found"):
        read_features(tmp_path / "nope.h5", "a.jpg")


def test_matches_round_trip(tmp_path):
    path = tmp_path / "m.h5"
    m = QueryMatches(np.array([0, 3]), np.array([10, 99]), np.array([0.5, 0.9], np.float32),
                     "sift-nn", ["db/1.jpg", "db/2.jpg"])
    with open_h5(path, "w") as fd:
        write_query_matches(fd, "q/a.jpg", m)
    back = read_all_matches(path)["q/a.jpg"]
    np.testing.assert_array_equal(back.point3D_id, m.point3D_id)
    assert back.db_images == m.db_images and back.matcher == "sift-nn"


def test_pairs_round_trip_keeps_rank_order(tmp_path):
    pairs = {"q1.jpg": ["d3.jpg", "d1.jpg", "d2.jpg"], "q2.jpg": ["d1.jpg"]}
    path = tmp_path / "pairs.txt"
    write_pairs(path, pairs)
    assert not path.read_text().endswith("\n")  # hloc writes no trailing newline
    assert read_pairs(path) == pairs


def test_poses_round_trip(tmp_path, rng):
    q = rng.normal(size=4)
    poses = {"seq-01/frame-000001.color.png": Rigid3d.from_quat_wxyz(q, rng.normal(size=3))}
    path = tmp_path / "poses.txt"
    write_poses(path, poses)
    line = path.read_text().split()
    assert len(line) == 8 and float(line[1]) >= 0  # name qw qx qy qz tx ty tz
    back = read_poses(path)["seq-01/frame-000001.color.png"]
    np.testing.assert_allclose(back.rotation, poses["seq-01/frame-000001.color.png"].rotation,
                               atol=1e-10)


def test_query_list_round_trip(tmp_path):
    queries = {"q.jpg": Camera("SIMPLE_RADIAL", 1920, 1080, (1600.5, 960, 540, -0.012))}
    path = tmp_path / "queries.txt"
    write_query_list(path, queries)
    assert read_query_list(path) == queries


@pytest.mark.parametrize(
    "reader, text, msg",
    [
        (read_pairs, "q.jpg d1.jpg\nq.jpg\n", "line 2: expected 'query_name db_name'"),
        (read_pairs, "q.jpg d1.jpg 0.93\n", "line 1"),
        (read_poses, "q.jpg 1 0 0 0 1 2\n", "line 1: expected 'name qw qx qy qz tx ty tz'"),
        (read_poses, "q.jpg 1 0 0 0 1 2 x\n", "line 1"),
        (read_poses, "q.jpg 1 0 0 0 nan 2 3\n", "non-finite"),
        (read_poses, "q.jpg 0 0 0 0 1 2 3\n", "invalid quaternion"),
        (read_query_list, "q.jpg PINHOLE 640 480\n", "line 1"),
        (read_query_list, "q.jpg PINHOLE 640 480 500 500 inf 240\n", "non-finite"),
        (read_query_list, "q.jpg PINHOLE 640 480 500 500 320\n", "takes 4 parameters"),
        (read_query_list, "q.jpg FISHEYE9 640 480 500 500 320 240\n", "unknown camera model"),
        (read_query_list, "# only a comment\n", "no queries"),
        (read_query_list, "q.jpg PINHOLE abc 480 500 500 320 240\n",
         "line 1: width 'abc' is not an integer"),
        (read_query_list, "q.jpg PINHOLE 640 4.5 500 500 320 240\n",
         "line 1: height '4.5' is not an integer"),
        (read_query_list, "q.jpg PINHOLE 640 480 500 five 320 240\n",
         "line 1: camera parameter 'five' is not a number"),
        (read_query_list, "\n# c\nq.jpg SIMPLE_RADIAL 640 480 -50 320 240 0\n",
         "line 3: focal length f must be > 0, got -50"),
        (read_query_list, "q.jpg PINHOLE 640 480 0 500 320 240\n", "line 1: focal length fx"),
        (read_query_list, "q.jpg PINHOLE 0 480 500 500 320 240\n", "line 1: invalid image size"),
        (read_query_list, "a.jpg PINHOLE 640 480 500 500 320 240\n\n"
                          "b.jpg PINHOLE 640 480 500 500 320 240\n"
                          "a.jpg PINHOLE 640 480 500 500 320 240\n",
         "line 4: query 'a.jpg' is already listed on line 1"),
        (read_query_list, "../q.jpg PINHOLE 640 480 500 500 320 240\n", "line 1: image name"),
        (read_pairs, "q.jpg d1.jpg\nq.jpg /abs/d2.jpg\n", "line 2: image name '/abs/d2.jpg'"),
        (read_pairs, "q.jpg ../d.jpg\n", "line 1: image name '../d.jpg' points outside"),
        (read_pairs, "q.jpg d1.jpg 0.93\n", "got 3 fields"),
        (read_poses, "q.jpg 1 0 0 0 1 2 3\nq.jpg 1 0 0 0 1 2 3\n",
         "line 2: pose of 'q.jpg' is already given on line 1"),
        (read_poses, "q.jpg 1 0 0 0 1 two 3\n", "line 1: pose value 'two' is not a number"),
        (read_poses, "q.jpg 1 0 0 inf 1 2 3\n", "line 1: non-finite"),
        (read_poses, "q.jpg -0 0 0 0 1 2 3\n", "line 1: invalid quaternion"),
        (read_poses, "C:q.jpg 1 0 0 0 1 2 3\n", "line 1: image name 'C:q.jpg' is an absolute"),
        (read_image_list, "a.jpg\n\n../b.jpg\n", "line 3: image name '../b.jpg' points outside"),
        (read_image_list, "# nothing\n\n", "no image names listed"),
    ],
)
def test_malformed_lines_name_file_and_line(tmp_path, reader, text, msg):
    path = tmp_path / "input.txt"
    path.write_text(text)
    with pytest.raises(DgclocError, match=msg) as err:
        reader(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    "name, msg",
    [
        ("", "empty image name"),
        ("/data/q.jpg", "absolute path"),
        ("C:/q.jpg", "absolute path"),
        ("c:q.jpg", "absolute path"),
        ("..", "outside the image folder"),
        ("db/../../q.jpg", "outside the image folder"),
        ("db\\q.jpg", "separate folders with '/'"),
        ("my q.jpg", "whitespace"),
        ("q.jpg\t", "whitespace"),
        ("q\x00.jpg", "control character"),
        ("q\x1b[31m.jpg", "control character"),
        ("./q.jpg", "'.' folder component"),
        ("db//q.jpg", "empty or '.' folder component"),
        ("db/", "empty or '.' folder component"),
        ("#q.jpg", "comment"),
    ],
)
def test_image_name_check_refuses_unsafe_names(name, msg):
    with pytest.raises(DgclocError, match=msg) as err:
        check_image_name(name, "list.txt")
    assert str(err.value).startswith("list.txt: ")


@pytest.mark.parametrize("name", ["q.jpg", "db/seq-01/frame-000000.color.png", "..q.jpg",
                                  "a..b/c.d", "déjà_vu/東京.jpg", "img:2.jpg"])
def test_image_name_check_accepts_relative_names(name):
    assert check_image_name(name) == name


def test_writers_refuse_names_they_could_not_read_back(tmp_path):
    pose = Rigid3d()
    cam = Camera("PINHOLE", 640, 480, (500, 500, 320, 240))
    with pytest.raises(DgclocError, match="whitespace"):
        write_pairs(tmp_path / "pairs.txt", {"q.jpg": ["my db.jpg"]})
    with pytest.raises(DgclocError, match="comment"):
        write_poses(tmp_path / "poses.txt", {"#q.jpg": pose})
    with pytest.raises(DgclocError, match="absolute"):
        write_query_list(tmp_path / "queries.txt", {"/q.jpg": cam})
    assert not list(tmp_path.iterdir())


def test_pairs_repeated_lines_are_dropped_with_one_warning(tmp_path, caplog):
    path = tmp_path / "pairs.txt"
    path.write_text("q1.jpg d3.jpg\nq1.jpg d1.jpg\nq1.jpg d3.jpg\nq2.jpg d1.jpg\n"
                    "q1.jpg d1.jpg\nq1.jpg d2.jpg\n")
    with caplog.at_level("WARNING", logger="dgcloc"):
        assert read_pairs(path) == {"q1.jpg": ["d3.jpg", "d1.jpg", "d2.jpg"], "q2.jpg": ["d1.jpg"]}
    [record] = caplog.records
    assert str(path) in record.getMessage() and "2 repeated pairs" in record.getMessage()
    caplog.clear()
    path.write_text("q.jpg d.jpg\nq.jpg d.jpg\n")
    with caplog.at_level("WARNING", logger="dgcloc"):
        read_pairs(path)
    assert "1 repeated pair " in caplog.records[0].getMessage()


def test_image_list_first_column_without_repeats(tmp_path, caplog):
    path = tmp_path / "list.txt"
    path.write_text("b.jpg PINHOLE 640 480 500 500 320 240\n# c.jpg\na.jpg\nb.jpg\n")
    with caplog.at_level("WARNING", logger="dgcloc"):
        assert read_image_list(path) == ["b.jpg", "a.jpg"]
    [record] = caplog.records
    assert str(path) in record.getMessage() and "1 repeated image name" in record.getMessage()


def test_pairs_self_pair_is_kept_with_a_warning(tmp_path, caplog):
    path = tmp_path / "pairs.txt"
    path.write_text("q.jpg q.jpg\nq.jpg d.jpg\n")
    with caplog.at_level("WARNING", logger="dgcloc"):
        assert read_pairs(path) == {"q.jpg": ["q.jpg", "d.jpg"]}
    [record] = caplog.records
    assert "1 self-pair " in record.getMessage()


def test_pairs_without_problems_do_not_warn(tmp_path, caplog):
    path = tmp_path / "pairs.txt"
    write_pairs(path, {"q.jpg": ["a.jpg", "b.jpg"]})
    with caplog.at_level("WARNING", logger="dgcloc"):
        read_pairs(path)
    assert not caplog.records


def test_poses_keep_the_direction_of_huge_or_tiny_quaternions(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("big.jpg 1e300 1e300 0 0 0 0 0\ntiny.jpg 1e-300 1e-300 0 0 0 0 0\n")
    expected = Rigid3d.from_quat_wxyz([1, 1, 0, 0], [0, 0, 0]).rotation
    for pose in read_poses(path).values():
        np.testing.assert_allclose(pose.rotation, expected, atol=1e-12)


def test_text_files_line_numbers_encoding_and_bom(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_bytes(b"q.jpg a.jpg\nq.jpg \xff.jpg\n")
    with pytest.raises(DgclocError, match="line 2: not UTF-8 text"):
        read_pairs(path)
    # A byte-order mark (Windows editors) is not part of the first name.
    path.write_bytes("\ufeffq.jpg a.jpg\n".encode())
    assert read_pairs(path) == {"q.jpg": ["a.jpg"]}
    # Lines are counted at newlines only, as editors count them.
    path.write_text("q.jpg a.jpg\x0c\nq.jpg\n")
    with pytest.raises(DgclocError, match="line 2: expected 'query_name db_name', got 1 field$"):
        read_pairs(path)
    with pytest.raises(DgclocError, match="file not found"):
        read_poses(tmp_path)


def test_missing_text_file(tmp_path):
    with pytest.raises(DgclocError, match="file not found"):
        read_pairs(tmp_path / "none.txt")


def test_atomic_outputs_get_normal_permissions(tmp_path):
    import os

    from dgcloc.io.atomic import write_text_atomic

    write_text_atomic(tmp_path / "out.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "out.txt").stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


@pytest.fixture(scope="module")
def binary_model(tmp_path_factory):
    """The Maupertuis model written in COLMAP's binary format by pycolmap."""
    import pycolmap
    from conftest import shared_path

    out = tmp_path_factory.mktemp("model")
    pycolmap.Reconstruction(shared_path("data", "real", "maupertuis_colmap_kapture",
                                        "reconstruction")).write(out)
    return out


@pytest.mark.parametrize("name, corrupt, msg", [
    ("points3D.bin", lambda b: b[:8] + b"\xff" * 64 + b[72:], "claims"),  # a track length
    ("points3D.bin", lambda b: b[:-5], "more than the file holds"),
    ("cameras.bin", lambda b: b[:-7], "ends inside a record"),
    ("images.bin", lambda b: b[:-24], "more than the file holds"),
    ("images.bin", lambda b: b + b"\0" * 3, "3 bytes follow its last record"),
    ("cameras.bin", lambda b: b[:12] + (99).to_bytes(4, "little") + b[16:],
     "unknown camera model id 99"),
])
def test_corrupt_binary_models_are_refused_before_pycolmap_reads_them(binary_model, tmp_path,
                                                                      name, corrupt, msg):
    """pycolmap trusts every count it reads: one corrupt track length drove it to 6 GB, and a
    cameras.bin 7 bytes short was read with another principal point. Each is refused at once,
    in one line naming the file."""
    import shutil

    from dgcloc.io.colmap import read_model

    model = tmp_path / "model"
    shutil.copytree(binary_model, model)
    (model / name).write_bytes(corrupt((model / name).read_bytes()))
    with pytest.raises(DgclocError, match=f"{name}: truncated or not a COLMAP {name}.*{msg}"):
        read_model(model)


def test_an_intact_binary_model_reads(binary_model):
    from dgcloc.io.colmap import read_model

    assert read_model(binary_model).num_points3D() > 0


@pytest.mark.parametrize("edit, msg", [
    (lambda g: _swap(g, "scores", np.zeros(2, np.float32)), "have shapes"),
    (lambda g: _swap(g, "scores", np.array([np.nan, 1, 1], np.float32)), "non-finite scores"),
    (lambda g: _swap(g, "point3D_id", np.array([1, -2, 3])), "integers ≥ 0"),
    (lambda g: _swap(g, "keypoint_index", np.array([0.5, 1, 2])), "integers ≥ 0"),
    (lambda g: g.__delitem__("scores"), "corrupt matches of 'q.jpg'"),
])
def test_corrupt_matches_are_refused(tmp_path, edit, msg):
    """A matches file whose arrays disagree in length, or hold NaN scores, was accepted."""
    path = tmp_path / "m.h5"
    with h5py.File(path, "w") as fd:
        write_query_matches(fd, "q.jpg", QueryMatches(np.arange(3), np.array([7, 8, 9]),
                                                      np.ones(3, np.float32), "sift-nn", ["a"]))
        edit(fd["q.jpg"])
    with pytest.raises(DgclocError, match=msg):
        read_all_matches(path)


def _swap(group, name, value) -> None:
    del group[name]
    group[name] = value
