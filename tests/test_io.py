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
    ],
)
def test_malformed_lines_name_file_and_line(tmp_path, reader, text, msg):
    path = tmp_path / "input.txt"
    path.write_text(text)
    with pytest.raises(DgclocError, match=msg) as err:
        reader(path)
    assert str(path) in str(err.value)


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
