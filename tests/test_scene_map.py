import numpy as np
import pycolmap
import pytest
from builders import toy_map
from conftest import shared_path

from dgcloc import features, scene_map
from dgcloc.errors import DgclocError
from dgcloc.io.features import read_features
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
    np.testing.assert_array_equal(loo.covisibility(), [[0, 2], [2, 0]])


def test_map_h5_round_trip(tmp_path):
    m = toy_map()
    m.save(tmp_path / "map.h5")
    back = SceneMap.load(tmp_path / "map.h5")
    for field in ("point_ids", "xyz", "track_offsets", "track_image", "obs_keypoint", "obs_point"):
        np.testing.assert_array_equal(getattr(back, field), getattr(m, field))
    assert back.image_names == m.image_names and back.cameras == m.cameras
    assert back.info()["points"] == 4


def test_mutual_nearest_neighbours():
    a = np.array([[0.0, 0], [10, 0], [10.4, 0]])
    b = np.array([[0.1, 0], [10.3, 0], [50, 50]])
    i, j = mutual_nearest_neighbours(a, b)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 0), (2, 1)]


def test_model_without_points_is_rejected(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.write(tmp_path)
    with pytest.raises(DgclocError, match="no 3D points"):
        scene_map.read_model(tmp_path)
    with pytest.raises(DgclocError, match="no COLMAP model"):
        scene_map.read_model(tmp_path / "..")
    with pytest.raises(DgclocError, match="not found"):
        scene_map.read_model(tmp_path / "missing")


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
    rec = scene_map.read_model(root / "reconstruction")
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
