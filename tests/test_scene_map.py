import re

import h5py
import numpy as np
import pycolmap
import pytest
from builders import toy_map
from conftest import shared_path

from dgcloc import features, scene_map
from dgcloc.errors import DgclocError
from dgcloc.geometry import Camera
from dgcloc.io.colmap import read_model
from dgcloc.io.features import read_features
from dgcloc.pairs import covisibility_pairs
from dgcloc.scene_map import SceneMap, mutual_nearest_neighbours


def test_leave_one_out_drops_observations_and_short_tracks():
    loo = toy_map().without_images(["a"])
    assert loo.image_names == ["b", "c"]
    # p1 and p3 keep one observation only -> dropped; p0 and p2 survive.
    assert loo.point_ids.tolist() == [10, 12]
    kp_b, pt_b = loo.observations(0)
    assert kp_b.tolist() == [1, 3] and loo.point_ids[pt_b].tolist() == [10, 12]
    kp_c, pt_c = loo.observations(1)
    assert kp_c.tolist() == [0, 4] and loo.point_ids[pt_c].tolist() == [10, 12]
    np.testing.assert_array_equal(loo.obs_align_error, [3, 5, 6, 7])
    np.testing.assert_array_equal(loo.xyz, toy_map().xyz[[0, 2]])
    assert loo.n_model_observations == 4
    np.testing.assert_array_equal(loo.covisibility().toarray(), [[0, 2], [2, 0]])


def test_map_h5_round_trip(tmp_path):
    m = toy_map()
    m.save(tmp_path / "map.h5")
    back = SceneMap.load(tmp_path / "map.h5")
    for field in ("point_ids", "xyz", "track_offsets", "track_image", "obs_keypoint", "obs_point"):
        np.testing.assert_array_equal(getattr(back, field), getattr(m, field))
    assert back.image_names == m.image_names and back.cameras == m.cameras
    assert back.info()["points"] == 4
    assert back.detector == "sift" and back.without_images(["a"]).detector == "sift"


def test_the_map_records_its_keypoints_and_their_descriptor_cost(tmp_path):
    m = toy_map()
    m.detector = "xfeat"
    m.save(tmp_path / "map.h5")
    back = SceneMap.load(tmp_path / "map.h5")
    assert back.detector == "xfeat" and back.without_images(["a"]).detector == "xfeat"
    info = back.info(tmp_path / "map.h5")
    assert info["descriptor_bytes"] == features.DESCRIPTOR_BYTES["xfeat"] == 64 * 2
    assert info["descriptor_map_mb"] == back.n_model_observations * 128 / 2**20


def test_mutual_nearest_neighbours():
    a = np.array([[0.0, 0], [10, 0], [10.4, 0]])
    b = np.array([[0.1, 0], [10.3, 0], [50, 50]])
    i, j = mutual_nearest_neighbours(a, b)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 0), (2, 1)]


def test_model_without_points_is_rejected(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.write(tmp_path)
    with pytest.raises(DgclocError, match="no 3D points"):
        read_model(tmp_path)
    with pytest.raises(DgclocError, match="no COLMAP model"):
        read_model(tmp_path / "..")
    with pytest.raises(DgclocError, match="not found"):
        read_model(tmp_path / "missing")


def test_not_a_map_file(tmp_path):
    import h5py

    with h5py.File(tmp_path / "x.h5", "w") as fd:
        fd["a"] = 1
    with pytest.raises(DgclocError, match="not a dgcloc map"):
        SceneMap.load(tmp_path / "x.h5")


def test_build_map_on_real_colmap_model(tmp_path):
    root = shared_path("data", "real", "maupertuis_colmap_kapture")
    fpath = tmp_path / "features.h5"
    features.main(root / "images", fpath, progress=False)
    rec = read_model(root / "reconstruction")
    m = scene_map.build_map(rec, fpath, exclude=["01.jpg"], progress=False)
    strict = scene_map.build_map(rec, fpath, exclude=["01.jpg"], progress=False, max_align_px=2)
    assert m.image_names == ["00.jpg", "02.jpg", "03.jpg"]
    for i, name in enumerate(m.image_names):
        kp_idx, pt_idx = m.observations(i)
        keypoints = read_features(fpath, name).keypoints
        assert len(np.unique(kp_idx)) == len(kp_idx) == len(np.unique(pt_idx))
        assert len(kp_idx) <= len(keypoints)
        proj = m.cameras[i].project(m.cam_from_world(i).transform(m.xyz[pt_idx]))
        err = np.linalg.norm(proj - keypoints[kp_idx], axis=1)
        lo, hi = m.obs_offsets[i], m.obs_offsets[i + 1]
        np.testing.assert_allclose(m.obs_align_error[lo:hi], err, atol=2e-3)
        # The threshold keeps exactly the close pairs.
        lo, hi = strict.obs_offsets[i], strict.obs_offsets[i + 1]
        assert hi - lo == (err <= 2).sum() > 0
    # 01.jpg is excluded: its observations are gone from the tracks.
    assert m.n_model_observations < sum(len(p.track.elements) for p in rec.points3D.values())
    np.testing.assert_array_equal(m.rgb[0], rec.points3D[int(m.point_ids[0])].color)


def tracks_map(track_lengths: np.ndarray, track_image: np.ndarray, n_images: int) -> SceneMap:
    """A map that has only tracks (no keypoint observations): all covisibility reads."""
    n_points = len(track_lengths)
    cam = Camera("PINHOLE", 100, 100, (50, 50, 50, 50))
    return SceneMap(
        point_ids=np.arange(n_points), xyz=np.zeros((n_points, 3)),
        rgb=np.zeros((n_points, 3), np.uint8), track_offsets=scene_map._csr(track_lengths),
        track_image=track_image, image_names=[f"{i}.jpg" for i in range(n_images)],
        cameras=[cam] * n_images, cam_from_world_q=np.tile([1.0, 0, 0, 0], (n_images, 1)),
        cam_from_world_t=np.zeros((n_images, 3)), obs_offsets=np.zeros(n_images + 1, np.int64),
        obs_keypoint=np.zeros(0, np.int64), obs_point=np.zeros(0, np.int64),
        obs_align_error=np.zeros(0, np.float32), n_model_observations=len(track_image))


def dense_covisibility(m: SceneMap) -> np.ndarray:
    """The former dense computation, kept here as the reference."""
    incidence = np.zeros((m.num_images, m.num_points), np.float32)
    incidence[m.track_image, np.repeat(np.arange(m.num_points), np.diff(m.track_offsets))] = 1
    covis = incidence @ incidence.T
    np.fill_diagonal(covis, 0)
    return covis.astype(np.int64)


def sparse_nbytes(matrix) -> int:
    return matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes


def test_sparse_covisibility_matches_the_dense_reference():
    rng = np.random.default_rng(3)
    lengths = rng.integers(0, 6, 300)  # empty tracks too
    track_image = rng.integers(0, 40, lengths.sum())  # may list an image twice in a track
    m = tracks_map(lengths, track_image, 40)  # some images see no point
    covis = m.covisibility()
    np.testing.assert_array_equal(covis.toarray(), dense_covisibility(m))
    assert covis.dtype == np.int64 and covis.has_sorted_indices
    assert np.all(covis.data > 0) and not covis.diagonal().any()
    for loo in (toy_map(), toy_map().without_images(["a"])):
        np.testing.assert_array_equal(loo.covisibility().toarray(), dense_covisibility(loo))
    np.testing.assert_array_equal(toy_map().incidence().toarray(),
                                  [[1, 1, 0, 1], [1, 1, 1, 0], [1, 0, 1, 1]])


def test_aachen_sized_covisibility_takes_memory_of_the_observations():
    """5,000 images × 1.5 M points: a dense image × point matrix would be 30 GB (float32);
    the sparse one grows with the 400 k track entries, the covisibility with the pairs."""
    n_images, n_points, n_seen = 5000, 1_500_000, 200_000
    rng = np.random.default_rng(0)
    first = rng.integers(0, n_images, n_seen)
    second = (first + rng.integers(1, n_images, n_seen)) % n_images
    lengths = np.r_[np.full(n_seen, 2), np.zeros(n_points - n_seen, np.int64)]
    m = tracks_map(lengths, np.c_[first, second].ravel(), n_images)
    entries = len(m.track_image)
    incidence = m.incidence()
    assert incidence.shape == (n_images, n_points) and incidence.nnz == entries
    assert sparse_nbytes(incidence) <= 16 * entries + 8 * (n_images + 1)
    covis = m.covisibility()
    pairs = int((lengths * (lengths - 1)).sum())  # ordered pairs of images sharing a point
    assert covis.shape == (n_images, n_images) and covis.sum() == pairs
    assert sparse_nbytes(covis) <= 16 * pairs + 8 * (n_images + 1)


def test_covisibility_pairs_rank_as_the_dense_matrix():
    """Most shared points first, ties by image order, images sharing none left out."""
    rng = np.random.default_rng(5)
    lengths = rng.integers(0, 5, 200)
    m = tracks_map(lengths, rng.integers(0, 25, lengths.sum()), 25)
    dense = dense_covisibility(m)
    for topk in (1, 4, 30):
        expected = {name: [m.image_names[j] for j in np.argsort(-dense[i], kind="stable")[:topk]
                           if dense[i, j] > 0] for i, name in enumerate(m.image_names)}
        assert covisibility_pairs(m, topk) == expected


@pytest.mark.parametrize("edit, msg", [
    (lambda fd: _replace(fd, "images/obs_offsets", fd["images/obs_offsets"][()][::-1]),
     "obs_offsets does not partition"),
    (lambda fd: _replace(fd, "images/names", np.array(["../../../../etc/passwd", "b", "c"],
                                                      dtype=h5py.string_dtype())),
     "etc/passwd"),
    (lambda fd: _replace(fd, "images/cam_from_world_qvec",
                         np.full_like(fd["images/cam_from_world_qvec"][()], np.nan)),
     "cam_from_world_qvec holds non-finite values"),
    (lambda fd: _replace(fd, "points3D/xyz", np.zeros((5, 2))), "xyz has shape (5, 2)"),
    (lambda fd: _replace(fd, "images/obs_point", fd["images/obs_point"][()] + 10**6),
     "obs_point holds indices outside"),
])
def test_a_corrupt_map_is_refused_on_load(tmp_path, edit, msg):
    """A map.h5 edited by hand or cut short gave another pose with no error; each such edit is
    refused when the map is loaded, in one line naming the file."""
    path = tmp_path / "map.h5"
    toy_map().save(path)
    with h5py.File(path, "a") as fd:
        edit(fd)
    with pytest.raises(DgclocError, match=f"map.h5: .*{re.escape(msg)}"):
        SceneMap.load(path)


def _replace(fd, name: str, value) -> None:
    del fd[name]
    fd[name] = value
