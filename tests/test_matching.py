from dataclasses import dataclass, replace

import numpy as np
import pytest

from dgcloc import matchers
from dgcloc.errors import DgclocError
from dgcloc.matchers.base import DatabaseView, Matches2D3D, QueryView, merge_matches
from dgcloc.matchers.sift_nn import SiftNNConfig, match_descriptors


def test_registry():
    assert "sift-nn" in matchers.available()
    assert matchers.create("sift-nn", ratio_threshold=0.7).conf.ratio_threshold == 0.7


def test_options_are_checked_by_the_matchers_own_config():
    """Which option belongs to which matcher comes from each matcher's declared config: a
    matcher registered here takes its own options, and nobody else's, with no other change."""

    @dataclass(frozen=True)
    class RadiusConfig:
        radius: float = 4.0

    @matchers.register("radius-test")
    class RadiusMatcher:
        config = RadiusConfig

    try:
        assert matchers.check_options("radius-test", {"radius": 2.0}) == {"radius": 2.0}
        assert matchers.parse_option("radius-test", "radius=2.5") == ("radius", 2.5)
        with pytest.raises(DgclocError, match="--merge is an option of dgcgnn, not of "
                                              "radius-test"):
            matchers.check_options("radius-test", {"merge": "before"}, {"merge": "--merge"})
        with pytest.raises(DgclocError, match="radius is an option of radius-test, not of "
                                              "sift-nn"):
            matchers.check_options("sift-nn", {"radius": 1.0})
        with pytest.raises(DgclocError, match="--max-db-images must be"):
            matchers.check_options("dgcgnn", {"max_db_images": 0})
    finally:
        matchers._REGISTRY.pop("radius-test")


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


def _views(rng, n2d=60, sizes=(40, 25, 5)):
    q = QueryView("q", rng.uniform(0, 640, (n2d, 2)), rng.uniform(-0.5, 0.5, (n2d, 2)),
                  rng.integers(0, 256, (n2d, 3)).astype(np.uint8), None)
    dbs, start = [], 0
    for i, m in enumerate(sizes):
        dbs.append(DatabaseView(f"d{i}", np.arange(start, start + m),
                                rng.uniform(-0.5, 0.5, (m, 2)),
                                rng.integers(0, 256, (m, 3)).astype(np.uint8), None))
        start += m // 2  # overlapping point ids between db images
    return q, dbs


def test_dgcgnn_matcher_batched_equals_per_image(tmp_path, rng):
    import torch

    from dgcloc.model import DGCGNN, save_matcher

    torch.manual_seed(0)
    save_matcher(DGCGNN(), tmp_path / "w.pt")
    matcher = matchers.create("dgcgnn", weights=tmp_path / "w.pt", threshold=0.0)
    q, dbs = _views(rng)
    merged = matcher.match(q, dbs)
    singles = merge_matches([matcher.match(q, [db]) for db in dbs])
    np.testing.assert_array_equal(merged.keypoint_index, singles.keypoint_index)
    np.testing.assert_array_equal(merged.point_index, singles.point_index)
    np.testing.assert_allclose(merged.scores, singles.scores, atol=1e-5)
    # The 5-point db image is below the 10-point minimum and contributes nothing.
    assert len(matcher.match(q, [dbs[2]])) == 0
    before = matchers.create("dgcgnn", weights=tmp_path / "w.pt", merge="before", threshold=0.0)
    pooled = before.match(q, dbs)
    all_points = set(np.concatenate([d.point_index for d in dbs]).tolist())
    assert len(pooled) > 0 and set(pooled.point_index.tolist()) <= all_points
    first = matchers.create("dgcgnn", weights=tmp_path / "w.pt", threshold=0.0, max_db_images=1)
    only = first.match(q, dbs)
    np.testing.assert_array_equal(only.point_index, matcher.match(q, dbs[:1]).point_index)


def test_dgcgnn_matches_only_the_strongest_query_keypoints(tmp_path, rng):
    """With max_query_keypoints, only the query's strongest keypoints go in, and the matches
    index the query's full keypoint list."""
    import torch

    from dgcloc.model import DGCGNN, save_matcher

    torch.manual_seed(0)
    save_matcher(DGCGNN(), tmp_path / "w.pt")
    q, dbs = _views(rng)
    q.scores = rng.uniform(0, 1, len(q.keypoints)).astype(np.float32)
    strong = np.sort(np.argsort(-q.scores)[:40])
    few = matchers.create("dgcgnn", weights=tmp_path / "w.pt", threshold=0.0,
                          max_query_keypoints=40)
    out = few.match(q, dbs)
    assert len(out) > 0 and np.isin(out.keypoint_index, strong).all()
    assert few.describe()["max_query_keypoints"] == 40
    subset = replace(q, keypoints=q.keypoints[strong], bearings=q.bearings[strong],
                     colors=q.colors[strong], scores=q.scores[strong])
    alone = matchers.create("dgcgnn", weights=tmp_path / "w.pt", threshold=0.0).match(subset, dbs)
    np.testing.assert_array_equal(out.keypoint_index, strong[alone.keypoint_index])
    np.testing.assert_allclose(out.scores, alone.scores, atol=1e-5)


def test_dgcgnn_matcher_needs_weights(tmp_path, monkeypatch):
    """Without shipped weights (a build that lacks them) the matcher says so in one line."""
    import pytest

    from dgcloc import DgclocError, layout

    monkeypatch.setattr(layout, "DEFAULT_WEIGHTS", tmp_path / "missing.pt")
    with pytest.raises(DgclocError, match="no default DGC-GNN weights"):
        matchers.create("dgcgnn")


def test_sift_run_imports_no_torch(tmp_path):
    """Creating the SIFT matcher, and a whole `dgcloc localize --matcher sift-nn` run, never
    import torch (DGC-GNN's dependency, 2.5 s of start-up)."""
    import subprocess
    import sys

    from conftest import shared_path

    create = subprocess.run([sys.executable, "-c", (
        "import sys; from dgcloc import matchers; matchers.create('sift-nn'); "
        "assert 'torch' not in sys.modules, 'torch imported'")], capture_output=True, text=True)
    assert create.returncode == 0, create.stderr
    scene = shared_path("data", "real", "maupertuis_colmap_kapture")
    run = subprocess.run([sys.executable, "-c", (
        "import sys; from dgcloc.cli import app; "
        f"app(['localize', '--images', '{scene / 'images'}', '--sfm', "
        f"'{scene / 'reconstruction'}', '--holdout', '01.jpg', '--workdir', '{tmp_path}'], "
        "standalone_mode=False); assert 'torch' not in sys.modules, 'torch imported'")],
        capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "poses.txt").exists()


def test_merge_before_match_hand_case():
    """Union of the retrieved images' points: sorted by id, each bearing and colour from the
    highest-ranked image that sees it; above the model's 1024 points, a seeded subset."""
    from dgcloc.matchers.dgcgnn import pool_points

    first = DatabaseView("a", np.array([7, 3, 5]), np.array([[0.7, 0], [0.3, 0], [0.5, 0]]),
                         np.array([[7] * 3, [3] * 3, [5] * 3], np.uint8), None)
    second = DatabaseView("b", np.array([5, 9, 3]), np.array([[-5.0, 0], [-9, 0], [-3, 0]]),
                          np.array([[50] * 3, [90] * 3, [30] * 3], np.uint8), None)
    pooled = pool_points([first, second])
    assert pooled.name == "a+b"
    np.testing.assert_array_equal(pooled.point_index, [3, 5, 7, 9])
    np.testing.assert_array_equal(pooled.bearings[:, 0], [0.3, 0.5, 0.7, -9.0])
    np.testing.assert_array_equal(pooled.colors[:, 0], [3, 5, 7, 90])
    swapped = pool_points([second, first])  # rank decides whose bearing a shared point keeps
    np.testing.assert_array_equal(swapped.bearings[:, 0], [-3.0, -5.0, 0.7, -9.0])


def test_merge_before_match_caps_the_union(tmp_path):
    import torch

    from dgcloc.model import DGCGNN, save_matcher

    torch.manual_seed(0)
    save_matcher(DGCGNN(), tmp_path / "w.pt")
    matcher = matchers.create("dgcgnn", weights=tmp_path / "w.pt", merge="before",
                              threshold=0.0, max_points=50)
    rng = np.random.default_rng(0)
    q, _ = _views(rng)
    dbs = [DatabaseView(f"d{i}", np.arange(40 * i, 40 * i + 60), rng.uniform(-0.5, 0.5, (60, 2)),
                        rng.integers(0, 256, (60, 3)).astype(np.uint8), None) for i in range(2)]
    out = matcher.match(q, dbs)  # 100 unique points, capped at 50
    assert len(np.unique(out.point_index)) <= 50 and len(out) > 0
    again = matcher.match(q, dbs)
    np.testing.assert_array_equal(out.point_index, again.point_index)  # seeded
