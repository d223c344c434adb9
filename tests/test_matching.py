import numpy as np

from dgcloc import matchers
from dgcloc.matchers.base import DatabaseView, Matches2D3D, QueryView, merge_matches
from dgcloc.matchers.sift_nn import SiftNNConfig, match_descriptors


def test_registry():
    assert "sift-nn" in matchers.available()
    assert matchers.create("sift-nn", ratio_threshold=0.7).conf.ratio_threshold == 0.7


def test_ratio_and_mutual_check(rng):
    base = rng.uniform(0, 1, (30, 128))
    query = base + rng.normal(0, 0.01, base.shape)
    db = base[::-1].copy()  # db[j] is query[29 - j]
    db = np.vstack([db, db[0] + rng.normal(0, 0.001, 128)])  # an ambiguous twin of query 29
    i, j, score = match_descriptors(query, db, SiftNNConfig())
    pairs = dict(zip(i.tolist(), j.tolist(), strict=True))
    assert 29 not in pairs  # the ratio test rejects the ambiguous one
    assert all(pairs[q] == 29 - q for q in range(29))
    assert np.all(score > 0.9)


def test_no_descriptors_no_matches():
    i, j, s = match_descriptors(np.zeros((0, 128)), np.ones((5, 128)), SiftNNConfig())
    assert len(i) == len(j) == len(s) == 0


def test_merge_after_match_keeps_max_score():
    a = Matches2D3D(np.array([0, 1]), np.array([5, 6]), np.array([0.5, 0.9], np.float32))
    b = Matches2D3D(np.array([0, 1]), np.array([5, 7]), np.array([0.8, 0.4], np.float32))
    m = merge_matches([a, b, Matches2D3D.empty()])
    got = sorted(zip(m.keypoint_index.tolist(), m.point_index.tolist(), m.scores.tolist(),
                     strict=True))
    assert got == [(0, 5, np.float32(0.8)), (1, 6, np.float32(0.9)), (1, 7, np.float32(0.4))]


def test_sift_nn_maps_db_keypoints_to_points(rng):
    desc = rng.uniform(0, 1, (10, 128))
    q = QueryView("q", np.zeros((10, 2)), np.zeros((10, 2)), np.zeros((10, 3), np.uint8), desc)
    db = DatabaseView("d", np.arange(100, 110), np.zeros((10, 2)), np.zeros((10, 3), np.uint8),
                      desc[::-1])
    m = matchers.create("sift-nn").match(q, [db])
    np.testing.assert_array_equal(m.point_index, 109 - m.keypoint_index)
    assert len(m) == 10
